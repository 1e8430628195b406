"""``pfp-rl train``: train a preset (or a variant of it) on collected expert data.

Examples:
    pfp-rl train --data data/intersection data/roundabout --eval-data data/test --preset cpu --out runs/cpu
    pfp-rl train ... --out runs/cpu --resume                        # continue where it stopped
    pfp-rl train ... --set dynamics.model=static --out runs/static  # the paper's Static baseline
    pfp-rl train ... --time-budget 60 --fit-forecast --out runs/cpu  # the shipped recipe: OUT/forecast/ after 55 min
    torchrun --nproc_per_node 2 -m pfp_rl.cli.train --data ... --out runs/ddp   # one process per rank
"""
from __future__ import annotations

import argparse
import os
import sys
import typing

from pfp_rl.cli.arguments import (
    add_threads_argument,
    apply_threads,
    checked_device,
    non_negative_int,
    positive_float,
    positive_int,
    writable_folder,
)
from pfp_rl.cli.errors import run_reporting_errors
from pfp_rl.config.parts import PRESETS
from pfp_rl.config.pfp_config import PFPConfig


def parse_value(text: str, annotation, *, where: str):
    """``text`` of ``--set PART.FIELD=text`` as the field's type (bool, int, float, str, a tuple of ints, or
    one of them or None: ``none``).

    Bools take true/false, yes/no, on/off or 1/0 (any case); ints refuse fractions; tuples take a JSON list
    or comma-separated values. Anything else raises a ValueError naming the field, the value and the type.
    """
    def refuse(expected: str) -> ValueError:
        return ValueError(f"--set {where}={text!r}: expected {expected}.")

    options = typing.get_args(annotation)
    if type(None) in options and len(options) == 2:  # X | None
        if text.strip().lower() in ("none", "null"):
            return None
        annotation = next(a for a in options if a is not type(None))
    if annotation is bool:
        value = {"true": True, "yes": True, "on": True, "1": True,
                 "false": False, "no": False, "off": False, "0": False}.get(text.strip().lower())
        if value is None:
            raise refuse("a bool (true/false, yes/no, on/off, 1/0)")
        return value
    if annotation is int:
        try:
            return int(text)
        except ValueError:
            raise refuse("an int") from None
    if annotation is float:
        try:
            return float(text)
        except ValueError:
            raise refuse("a number") from None
    if annotation is str:
        return text
    if typing.get_origin(annotation) is tuple:
        items = text.strip().strip("[]()")
        try:
            value = tuple(int(v) for v in items.replace(",", " ").split())
        except ValueError:
            raise refuse("integers, as [8, 16] or 8,16") from None
        args = typing.get_args(annotation)
        if args and args[-1] is not Ellipsis and len(value) != len(args):
            raise refuse(f"{len(args)} integers")
        return value
    raise refuse(f"a value of type {annotation}")


def parse_overrides(config: PFPConfig, items: list[str]) -> PFPConfig:
    """Apply ``part.field=value`` overrides, each value parsed to the field's type (:func:`parse_value`)."""
    changes: dict[str, dict] = {}
    for item in items:
        key, sep, text = item.partition("=")
        part, dot, name = key.partition(".")
        if not sep or not dot:
            raise ValueError(f"--set expects PART.FIELD=VALUE (e.g. dynamics.model=static), got {item!r}.")
        if part not in config.to_dict() or not isinstance(config.to_dict()[part], dict):
            raise ValueError(f"Unknown config part {part!r} in --set {item!r}; parts: "
                             f"{[k for k, v in config.to_dict().items() if isinstance(v, dict)]}.")
        if name not in config.to_dict()[part]:
            raise ValueError(f"Unknown field {name!r} of {part!r} in --set {item!r}; fields: "
                             f"{sorted(config.to_dict()[part])}.")
        annotation = typing.get_type_hints(type(getattr(config, part)))[name]
        changes.setdefault(part, {})[name] = parse_value(text, annotation, where=key)
    return config.replace(**changes) if changes else config


def add_config_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="cpu", choices=PRESETS, help="model / training preset (default cpu)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="PART.FIELD=VALUE",
                   help="change one config field, e.g. --set distribution.probabilistic=false (repeatable)")


def build_config(args: argparse.Namespace) -> PFPConfig:
    config = parse_overrides(PFPConfig.preset(args.preset), args.overrides)
    train = {name: getattr(args, name) for name in ("steps", "batch_size", "lr", "lr_final", "pretrain_steps",
                                                     "pretrain_lr", "seed", "eval_every", "checkpoint_every",
                                                     "log_every")
             if getattr(args, name, None) is not None}
    return config.replace(train=train) if train else config


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("train", help="train the model on expert data", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_arguments(p)
    p.set_defaults(func=run)


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", nargs="+", required=True, metavar="PATH", help="dataset folders from `pfp-rl collect`")
    p.add_argument("--eval-data", nargs="+", default=None, metavar="PATH",
                   help="held-out dataset folders for the periodic evaluation (default: fixed training batches)")
    p.add_argument("--out", required=True, help="run folder (checkpoints, logs, summary)")
    add_config_arguments(p)
    p.add_argument("--steps", type=positive_int, help="optimisation steps (default: the preset's)")
    p.add_argument("--batch-size", type=positive_int, help="sequences per step and rank")
    p.add_argument("--lr", type=positive_float, help="Adam learning rate (default: the preset's; paper 3e-4, cpu 1e-3)")
    p.add_argument("--lr-final", type=positive_float,
                   help="decay the rate from --lr to this along a cosine over the steps (default: constant)")
    p.add_argument("--pretrain-steps", type=non_negative_int, help="single-frame perception pre-training steps, then frozen")
    p.add_argument("--pretrain-lr", type=positive_float, help="Adam learning rate of the pre-training (default: --lr)")
    p.add_argument("--seed", type=int)
    p.add_argument("--eval-every", type=positive_int)
    p.add_argument("--checkpoint-every", type=positive_int)
    p.add_argument("--log-every", type=positive_int)
    p.add_argument("--eval-sequences", type=positive_int, default=16, help="sequences of the periodic evaluation")
    p.add_argument("--time-budget", type=positive_float, default=None, metavar="MINUTES",
                   help="stop (with a checkpoint) after this many minutes of training")
    p.add_argument("--fit-forecast", action="store_true",
                   help="then fit the ego's control forecast on the trained world model, as `pfp-rl fit-forecast` "
                        "does with its defaults on --data (and --eval-data), into OUT/forecast/: the shipped model's "
                        "last stage. With --time-budget, the training stops --forecast-reserve minutes earlier")
    p.add_argument("--forecast-reserve", type=positive_float, default=5.0, metavar="MINUTES",
                   help="minutes of --time-budget kept for --fit-forecast (default 5: the fit takes 3.5-4.2 min on "
                        "one core)")
    p.add_argument("--forecast-data", nargs="+", default=None, metavar="PATH",
                   help="with --fit-forecast: more folders the forecast is fitted on, beside --data; the world model "
                        "never sees them (the shipped recipe adds 200 intersection episodes here)")
    p.add_argument("--forecast-windows", type=positive_int, default=8192,
                   help="--fit-forecast's windows (default 8192)")
    p.add_argument("--forecast-steps", type=positive_int, default=3000,
                   help="--fit-forecast's AdamW steps per member (default 3000)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoints/latest.pt")
    p.add_argument("--device", default=None, help="cpu, cuda, cuda:1 ... (default: cuda if available)")
    add_threads_argument(p, help="torch threads per process (default: torch's; 0 = torch's default); 1 is safest "
                                 "on a shared machine")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.add_argument("--compile", action="store_true",
                   help="torch.compile the networks (opt-in: ~1.1x per step on CPU after minutes of compiling)")
    p.add_argument("--perception-from", default=None, metavar="CKPT",
                   help="start from this checkpoint's pre-trained, frozen perception instead of pre-training "
                        "(e.g. another run's checkpoints/perception.pt)")
    p.add_argument("--init-from", default=None, metavar="CKPT",
                   help="fine-tune: start every weight from this checkpoint of the same model config (e.g. the "
                        "shipped pfp_rl/assets/cpu.pt), its perception frozen, no pre-training")


def _training_budget_s(args: argparse.Namespace) -> float | None:
    """Seconds of the main training loop: --time-budget, less --forecast-reserve with --fit-forecast."""
    if args.time_budget is None:
        return None
    if not args.fit_forecast:
        return 60 * args.time_budget
    if args.time_budget <= args.forecast_reserve:
        raise ValueError(f"--time-budget {args.time_budget:g} leaves no training time after --forecast-reserve "
                         f"{args.forecast_reserve:g} (minutes) for --fit-forecast; give a budget above the reserve.")
    return 60 * (args.time_budget - args.forecast_reserve)


def run(args: argparse.Namespace) -> int:
    import time

    from pfp_rl.training.loop import train

    started = time.monotonic()
    if args.forecast_data and not args.fit_forecast:
        raise ValueError("--forecast-data names the folders --fit-forecast fits the forecast on; add --fit-forecast, "
                         "or leave --forecast-data out.")
    apply_threads(args.threads)
    config = build_config(args)
    device = checked_device(args.device)
    out = writable_folder(args.out, "--out")
    budget_s = _training_budget_s(args)
    if args.fit_forecast:  # checked, and its code loaded, before the hour of training
        from pfp_rl.training.distributed import default_device
        from pfp_rl.training.forecast_fit import check_forecastable
        from pfp_rl.training.forecast_run import ForecastFitSettings, describe_fit, fit_forecast_run

        check_forecastable(config)
    result = train(config, data=args.data, eval_data=args.eval_data, out=args.out, device=args.device,
                   resume=args.resume, progress=not args.no_progress, eval_sequences=args.eval_sequences,
                   time_budget_s=budget_s, compile=args.compile, perception_from=args.perception_from,
                   init_from=args.init_from)
    if result.rank_digests and len(result.rank_digests) > 1 and len(set(result.rank_digests)) > 1:
        print("pfp-rl train: warning: ranks ended with different weights", file=sys.stderr)
    if os.environ.get("RANK", "0") != "0":
        return 0
    print(f"trained {result.step} steps in {result.seconds:.0f} s ({result.stopped}); checkpoint {result.checkpoint}")
    if args.fit_forecast:
        settings = ForecastFitSettings(windows=args.forecast_windows, steps=args.forecast_steps)
        summary = fit_forecast_run(result.checkpoint, [*args.data, *(args.forecast_data or [])], out / "forecast",
                                   settings=settings, eval_data=args.eval_data, device=device or default_device(),
                                   progress=not args.no_progress)
        print(describe_fit(summary))
        print(f"the world model and its forecast in {time.monotonic() - started:.0f} s; the model to use: "
              f"{summary['checkpoint']}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point for ``python -m pfp_rl.cli.train`` (what torchrun runs on each rank)."""
    parser = argparse.ArgumentParser(prog="pfp-rl train", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_arguments(parser)
    args = parser.parse_args(argv)
    return run_reporting_errors("train", lambda: run(args))


if __name__ == "__main__":
    sys.exit(main())
