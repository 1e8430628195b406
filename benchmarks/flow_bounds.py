"""How well can the future flow be known at the present? Flow EPE per horizon of predictors that need no learning.

A sampled frame's flow label is the displacement that leads to it from the frame before
(:func:`pfp_rl.data.sampling.flows_into_frames`), so *Repeat frame*'s flow (the present frame's label, t-1 -> t)
is known at the present. This script puts beside it what else a predictor can have (docs/LEARNING.md,
"The ego's odometry"):

- its linear extrapolation ``2 F(t) - F(t-1)`` (constant acceleration);
- the rigid flow of the ego's last applied speed and steering (frame t-1's, applied t-1 -> t), through the
  map :class:`pfp_rl.models.odometry_flow.OdometryFlow` fitted on ``--fit-data`` as training fits it
  (:func:`pfp_rl.training.calibrate.calibrate_odometry`);
- the same map on the next controls (frame t's, the ego's decision at t): an oracle, not known at t;
- optionally models' predicted flow (one present-distribution sample).

    python benchmarks/flow_bounds.py --data data/val_intersection data/val_roundabout \
        --fit-data data/intersection data/roundabout --checkpoint pfp_rl/assets/cpu.pt --out docs/flow_bounds.md
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from pfp_rl import keys  # noqa: E402
from pfp_rl.config.pfp_config import PFPConfig  # noqa: E402
from pfp_rl.data.sampling import SequenceSampler  # noqa: E402
from pfp_rl.data.sources import fixed_batches, open_datasets  # noqa: E402
from pfp_rl.evaluation.markdown import markdown_table  # noqa: E402
from pfp_rl.evaluation.metrics import epe_per_image  # noqa: E402
from pfp_rl.models.odometry_flow import OdometryFlow  # noqa: E402
from pfp_rl.training.calibrate import calibrate_odometry  # noqa: E402
from pfp_rl.training.checkpoint import load_model  # noqa: E402


def _epe(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Per-image EPE [B, N_f] of pred [B, N_f, 2, H, W] (or one field [B, 2, H, W] for every horizon)."""
    if pred.dim() == 4:
        pred = pred[:, None].expand_as(target)
    return epe_per_image(pred.flatten(0, 1), target.flatten(0, 1), valid.flatten(0, 1)).view(target.shape[:2])


@torch.no_grad()
def flow_bounds(data: list[str], fit_data: list[str], *, checkpoints: list[str], preset: str = "cpu",
                sequences: int = 64, fit_batches: int = 16) -> tuple[list[str], dict[str, list[float]], float]:
    """Mean flow EPE per horizon of each predictor on ``sequences`` fixed windows of ``data``; returns the
    horizons' titles, the rows and the odometry fit's own error on ``fit_data`` (pixels)."""
    config = PFPConfig.preset(preset) if not checkpoints else load_model(checkpoints[0]).config
    t, n_f = config.data.present_index, config.data.future_frames
    torch.manual_seed(0)
    sample = SequenceSampler(open_datasets(fit_data, config), sequence_length=config.data.sequence_length,
                             batch_size=8, present_index=t)
    odometry = OdometryFlow(output_size=tuple(config.data.image_size))
    fit_error = calibrate_odometry(odometry, sample, controls_index=t - 1, batches=fit_batches)
    models = {Path(c).name: load_model(c).with_latent_source("present") for c in checkpoints}
    rows: dict[str, list[torch.Tensor]] = {name: [] for name in (
        "Repeat frame (the present frame's flow, t-1 -> t)", "constant acceleration, 2 F(t) - F(t-1)",
        "odometry of the last controls (frame t-1's)", "odometry of the next controls (frame t's: an oracle)",
        *(f"model {name} (sample)" for name in models))}
    names = list(rows)
    speed, steering = keys.SPEED, keys.STEERING
    for batch in fixed_batches(data, config, sequences=sequences, batch_size=8):
        flow, valid = batch.get(keys.FLOW).float(), batch.get(keys.FLOW_VALID).bool()
        target, target_valid = flow[:, t + 1 : t + 1 + n_f], valid[:, t + 1 : t + 1 + n_f]
        predictions = [flow[:, t], 2 * flow[:, t] - flow[:, t - 1],
                       odometry(batch.get(speed)[:, t - 1], batch.get(steering)[:, t - 1]),
                       odometry(batch.get(speed)[:, t], batch.get(steering)[:, t])]
        predictions += [model(batch.clone(False)).get(keys.PRED_FLOW) for model in models.values()]
        for name, pred in zip(names, predictions):
            rows[name].append(_epe(pred, target, target_valid))
    titles = [f"+{h / config.data.frame_rate:.1f} s" for h in range(1, n_f + 1)]
    return titles, {name: torch.cat(v).nanmean(0).tolist() for name, v in rows.items()}, fit_error


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", nargs="+", required=True, help="held-out dataset folders")
    parser.add_argument("--fit-data", nargs="+", required=True, help="training folders the odometry map is fitted on")
    parser.add_argument("--checkpoint", nargs="*", default=[], help="models whose predicted flow to add")
    parser.add_argument("--preset", default="cpu", help="the config of the windows when no checkpoint is given")
    parser.add_argument("--sequences", type=int, default=64)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", help="also write the table to this Markdown file")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    titles, rows, fit_error = flow_bounds(args.data, args.fit_data, checkpoints=args.checkpoint, preset=args.preset,
                                          sequences=args.sequences)
    table = markdown_table(["flow EPE px (lower is better)", *titles, "mean"],
                           [[name, *(f"{v:.2f}" for v in values), f"{sum(values) / len(values):.2f}"]
                            for name, values in rows.items()])
    text = (f"Flow EPE per horizon, {args.sequences} windows of {', '.join(args.data)}; the odometry map fitted on "
            f"{', '.join(args.fit_data)} (fit error {fit_error:.2f} px on static pixels).\n\n"
            f"`python benchmarks/flow_bounds.py {' '.join(sys.argv[1:] if argv is None else argv)}`\n\n{table}\n")
    print(text)
    if args.out:
        Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
