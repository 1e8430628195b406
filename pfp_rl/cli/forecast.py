"""``pfp-rl fit-forecast``: fit the ego's control forecast on a trained world model, which stays as it is.

The odometry of a model trained with ``decoder.odometry_controls="last"`` (the ``cpu`` preset) moves the present
along the controls applied over the last frame. This fits a forecast of the controls to come
(:mod:`pfp_rl.training.forecast_fit`): the windows of ``--data`` are encoded once, each of ``--members``
predictors is fitted on its own bootstrap of them, and a familiarity gate keeps the forecast to scenes like
those windows (elsewhere the last controls). The shipped ``cpu.pt`` is the one-hour recipe's model with this
forecast (README, "The shipped model").

Example:
    pfp-rl fit-forecast --checkpoint runs/cpu/checkpoints/latest.pt --data data/intersection data/roundabout \\
        --eval-data data/val_intersection --out runs/cpu_forecast
"""
from __future__ import annotations

import argparse

from pfp_rl.cli.arguments import (add_threads_argument, apply_threads, checked_device, positive_float, positive_int,
                                  writable_folder)


def _top_speed(text: str) -> float | str:
    return "none" if text == "none" else positive_float(text)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("fit-forecast", help="fit the ego's control forecast on a trained world model",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", default=None,
                   help="the world model (default: the shipped pfp_rl/assets/cpu.pt); it reads the last controls or "
                        "already forecasts them (then its forecast is fitted afresh)")
    p.add_argument("--data", nargs="+", required=True, metavar="PATH", help="the world model's training folders")
    p.add_argument("--eval-data", nargs="+", default=None, metavar="PATH",
                   help="held-out folders: the forecast's loss beside the last controls' on 256 of their windows")
    p.add_argument("--out", required=True, help="run folder: writes OUT/checkpoints/latest.pt and OUT/summary.json")
    p.add_argument("--members", type=positive_int, default=5, help="predictors averaged (default 5)")
    p.add_argument("--windows", type=positive_int, default=8192, help="training windows encoded (default 8192)")
    p.add_argument("--steps", type=positive_int, default=3000, help="AdamW steps per member (default 3000)")
    p.add_argument("--batch-size", type=positive_int, default=64)
    p.add_argument("--lr", type=positive_float, default=1e-3)
    p.add_argument("--weight-decay", type=float, default=0.05)
    p.add_argument("--feature-noise", type=float, default=0.5, help="std of the Gaussian noise on z_t (default 0.5)")
    p.add_argument("--top-speed", type=_top_speed, default=None, metavar="M/S|none",
                   help="decoder.forecast_top_speed (default: the encoded windows' 99th percentile of speed; none: "
                        "no limit)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default=None, help="cpu, cuda, ... (default: cuda if available)")
    add_threads_argument(p)
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pfp_rl.cli.defaults import checkpoint_or_default
    from pfp_rl.training.distributed import default_device
    from pfp_rl.training.forecast_run import ForecastFitSettings, describe_fit, fit_forecast_run

    apply_threads(args.threads)
    device = checked_device(args.device) or default_device()
    out = writable_folder(args.out, "--out")
    top_speed = "data" if args.top_speed is None else None if args.top_speed == "none" else args.top_speed
    settings = ForecastFitSettings(members=args.members, windows=args.windows, steps=args.steps,
                                   batch_size=args.batch_size, lr=args.lr, weight_decay=args.weight_decay,
                                   feature_noise=args.feature_noise, top_speed=top_speed, seed=args.seed)
    summary = fit_forecast_run(checkpoint_or_default(args.checkpoint), args.data, out, settings=settings,
                               eval_data=args.eval_data, device=device, progress=not args.no_progress)
    print(describe_fit(summary))
    return 0
