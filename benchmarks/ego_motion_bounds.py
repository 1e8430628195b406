"""How much of a forecast is the ego's own motion? M_perception of one model with its view moved along other controls.

An ego-centred view moves with the ego, and the present path moves the present frame along the odometry of a
speed and a steering angle (:mod:`pfp_rl.models.odometry_flow`). This script scores one checkpoint, on the same
windows and draws, with step i's odometry reading:

- ``model``: what the model reads (the last applied controls, or its own forecast with
  ``decoder.odometry_controls="predicted"``);
- ``true``: the expert's true controls of frame t+i-1 (an oracle: the future itself);
- ``true steering``, ``true speed``: one of them true, the other the last applied one (oracles too).

The gap between ``model`` and ``true`` is what forecasting the ego's controls can win (docs/LEARNING.md, "The
ego's own future"). The oracles replace only the controls the view moves along; nothing else changes.

    python benchmarks/ego_motion_bounds.py --checkpoint pfp_rl/assets/cpu.pt --data data/val_intersection data/val_roundabout
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from unittest import mock

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from pfp_rl.data.sources import fixed_batches  # noqa: E402
from pfp_rl.evaluation.evaluate import evaluate  # noqa: E402
from pfp_rl.evaluation.markdown import markdown_table  # noqa: E402
from pfp_rl.models.present_path import PresentAnchoredDecoders  # noqa: E402
from pfp_rl.training.checkpoint import load_model  # noqa: E402

SOURCES: tuple[str, ...] = ("model", "true", "true steering", "true speed")
_FORWARD = PresentAnchoredDecoders.forward


def _oracle(source: str):
    """A present-path forward whose step i reads frame t+i's true speed and/or steering (the rest the last ones)."""

    def forward(self, g, pixels, speed=None, steering=None, ego_speed=None, ego_steering=None):
        p, n = self.present_index, g.shape[-4]
        true = [x[..., p : p + n, :] for x in (speed, steering)]
        last = [x[..., p - 1 : p, :].expand_as(y) for x, y in zip((speed, steering), true)]
        keep = {"true": (True, True), "true steering": (False, True), "true speed": (True, False)}[source]
        chosen = [t if k else l for t, l, k in zip(true, last, keep)]
        return _FORWARD(self, g, pixels, speed, steering, ego_speed=chosen[0], ego_steering=chosen[1])

    return forward


def ego_motion_bounds(checkpoint: str, data: list[str], *, sequences: int = 64, seed: int = 1234) -> dict[str, dict]:
    """Per source, M_perception of one present-distribution sample (mean and per horizon) and the three tasks'
    means, on ``sequences`` fixed windows of ``data`` (``pfp-rl eval``'s windows and draws)."""
    model = load_model(checkpoint).eval()
    if not model.io.odometry or model.present_path is None:
        raise ValueError(f"{checkpoint} moves no view along an odometry (decoder.odometry=False): there is no ego "
                         f"motion to replace.")
    if model.config.data.present_index < 1:
        raise ValueError("The oracles compare with the last applied controls: the model needs data.past_frames >= 2.")
    batches = fixed_batches(data, model.config, sequences=sequences, batch_size=8, seed=seed)
    rows = {}
    for source in SOURCES:
        patch = (mock.patch.object(PresentAnchoredDecoders, "forward", _oracle(source)) if source != "model"
                 else mock.patch.object(PresentAnchoredDecoders, "forward", _FORWARD))
        torch.manual_seed(seed)
        with patch, torch.no_grad():
            rows[source] = evaluate(model, batches, num_samples=2)["perception"]["sample"]
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", default="pfp_rl/assets/cpu.pt")
    parser.add_argument("--data", nargs="+", required=True)
    parser.add_argument("--sequences", type=int, default=64)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    rows = ego_motion_bounds(args.checkpoint, args.data, sequences=args.sequences)
    table = [[source, f"{r['mean']['m_perception']:+.1f}%", " ".join(f"{v:+.0f}" for v in r["m_perception"]),
              f"{r['mean']['segmentation']:.3f}", f"{r['mean']['depth']:.3f}", f"{r['mean']['flow']:.2f}"]
             for source, r in rows.items()]
    print(f"{args.checkpoint} on {' '.join(args.data)}, {args.sequences} windows, one sample:\n")
    print(markdown_table(["the view moves along", "M_perception", "per horizon", "seg mIoU", "depth SILog",
                          "flow EPE px"], table))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
