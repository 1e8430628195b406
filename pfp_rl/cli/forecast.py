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
import json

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
    import torch

    from pfp_rl.cli.defaults import checkpoint_or_default
    from pfp_rl.training.checkpoint import load_model, save_checkpoint
    from pfp_rl.training.distributed import default_device
    from pfp_rl.training.forecast_fit import (check_forecastable, encode_windows, fit_ego_forecast, forecast_loss,
                                              with_forecast)

    apply_threads(args.threads)
    device = checked_device(args.device) or default_device()
    out = writable_folder(args.out, "--out")
    checkpoint = checkpoint_or_default(args.checkpoint)
    world = load_model(checkpoint, device=device)
    check_forecastable(world)  # before minutes of encoding
    progress = not args.no_progress
    windows = encode_windows(world, args.data, windows=args.windows, seed=args.seed, progress=progress)
    if args.top_speed is None:  # the fastest the fitted windows go, bar the top percent
        top_speed = round(float(torch.quantile(windows.get("speed").flatten(), 0.99)), 2)
    else:
        top_speed = None if args.top_speed == "none" else args.top_speed
    model = with_forecast(world, members=args.members, top_speed=top_speed).to(device)
    result = fit_ego_forecast(model, windows, steps=args.steps, batch_size=args.batch_size, lr=args.lr,
                              weight_decay=args.weight_decay, feature_noise=args.feature_noise, seed=args.seed,
                              progress=progress)
    summary = {"started_from": str(checkpoint), "data": list(args.data), "top_speed": top_speed,
               **{k: getattr(result, k) for k in ("steps", "windows", "last_controls_loss", "member_loss_start",
                                                  "member_loss_end", "gate")}}
    held = ""
    if args.eval_data:
        heldout = encode_windows(world, args.eval_data, windows=256, seed=1234, progress=False)
        scales = dict(speed_scale=model.config.control.speed_scale, steering_scale=model.config.control.steering_scale)
        with torch.no_grad():
            summary["heldout_loss"] = {"last_controls": float(forecast_loss(None, heldout, **scales)),
                                       "forecast": float(forecast_loss(model.parts["ego_controls"], heldout, **scales))}
        held = (f"; held-out {summary['heldout_loss']['forecast']:.3f} against the last controls' "
                f"{summary['heldout_loss']['last_controls']:.3f}")
    path = save_checkpoint(out / "checkpoints" / "latest.pt", model=model.cpu(), step=args.steps, rng=False,
                           extra={"perception_frozen": model.perception_frozen, "forecast_from": str(checkpoint)})
    summary["checkpoint"] = str(path)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"forecast loss {sum(result.member_loss_end) / len(result.member_loss_end):.3f} on the fitted windows "
          f"against the last controls' {result.last_controls_loss:.3f}{held}; gate full below a distance of "
          f"{result.gate['full_below']:.0f}, closed above {result.gate['none_above']:.0f}; wrote {path}")
    return 0
