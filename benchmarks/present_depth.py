"""The present frame's depth of a model: its depth head against the depth label's ray cast of its segmentation.

Our depth label is the free-space range along each bearing from the ego (:func:`pfp_rl.envs.labels.free_space_depth`),
a function of the segmentation. This script measures, on the present frame t of fixed windows, the SILog
(per image, then averaged as ``eval`` does) of the depth a present path anchors the future on
(docs/LEARNING.md, "The depth from the rays"):

- the single-frame depth head's (``decoder.present_depth="head"``);
- the ray cast of the present frame's class probabilities (``"rays"``, :class:`pfp_rl.models.ray_depth.RayCastDepth`);
- the ray cast of the true segmentation: 0 up to float error, a check that the cast is the label's.

    python benchmarks/present_depth.py --checkpoint pfp_rl/assets/cpu.pt \
        --data data/val_intersection data/val_roundabout --data data/val_highway
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from pfp_rl import keys  # noqa: E402
from pfp_rl.data.sources import fixed_batches  # noqa: E402
from pfp_rl.envs.labels import BLOCKING_CLASSES, CLASSES  # noqa: E402
from pfp_rl.evaluation.markdown import markdown_table  # noqa: E402
from pfp_rl.evaluation.metrics import silog_per_image  # noqa: E402
from pfp_rl.models.ray_depth import RayCastDepth  # noqa: E402
from pfp_rl.training.checkpoint import load_model  # noqa: E402

ROWS = ("depth head", "ray cast of the predicted segmentation", "ray cast of the true segmentation")


@torch.no_grad()
def present_depth_errors(checkpoint: str, data: list[str], *, sequences: int = 64) -> dict[str, float]:
    """Mean present-frame SILog of each row of :data:`ROWS` on ``sequences`` fixed windows of ``data``."""
    model = load_model(checkpoint).eval()
    path, config = model.present_path, model.config
    if path is None:
        raise ValueError(f"{checkpoint} has no present path (decoder.present_path='none'): it anchors no present depth.")
    cast = RayCastDepth(config.data.image_size, config.data.metres_per_pixel or 1.0, BLOCKING_CLASSES)
    path.ray_depth = None  # present() then gives the head's depth, whichever present_depth the checkpoint has
    t, errors = path.present_index, {name: [] for name in ROWS}
    for batch in fixed_batches(data, config, sequences=sequences, batch_size=8):
        logits, head = path.present(batch.get(keys.PIXELS))
        truth = torch.nn.functional.one_hot(batch.get(keys.SEGMENTATION)[:, t].clamp_min(0), len(CLASSES))
        depth, valid = batch.get(keys.DEPTH)[:, t].float(), batch.get(keys.DEPTH_VALID)[:, t].bool()
        for name, pred in zip(ROWS, (head.exp(), cast(logits.softmax(-3)).exp(),  # what "rays" anchors on
                                     cast(truth.permute(0, 3, 1, 2).float()).exp())):
            errors[name].append(silog_per_image(pred, depth, valid))
    return {name: float(torch.cat(v).nanmean()) for name, v in errors.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default="pfp_rl/assets/cpu.pt")
    parser.add_argument("--data", nargs="+", action="append", required=True,
                        help="dataset folders of one column (repeat --data for more columns)")
    parser.add_argument("--sequences", type=int, default=64)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    columns = [present_depth_errors(args.checkpoint, data, sequences=args.sequences) for data in args.data]
    table = markdown_table(["present-frame depth SILog (lower is better)", *(", ".join(d) for d in args.data)],
                           [[name, *(f"{c[name]:.3f}" for c in columns)] for name in ROWS])
    print(f"{args.sequences} windows per column, `{args.checkpoint}`.\n\n"
          f"`python benchmarks/present_depth.py {' '.join(sys.argv[1:] if argv is None else argv)}`\n\n{table}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
