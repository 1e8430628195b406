"""``pfp-rl demo``: collect expert data, train the cpu preset briefly, fit its forecast of the ego's controls,
evaluate, draw sampled futures.

Takes about 9 minutes on 2 CPU cores (9.3 and 10.0 min measured on one core beside a training run) and ends by printing
where the data, checkpoint, tables and pictures are. ``--quick`` is a smoke run of about 15 s on the debug preset
(15-18 s measured with ``--threads 1`` on one core, a training run on the other).
"""
from __future__ import annotations

import argparse

from pfp_rl.cli.arguments import (
    add_threads_argument,
    apply_threads,
    checked_device,
    positive_float,
    positive_int,
    writable_folder,
)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("demo", help="end to end: collect, train, evaluate, visualize",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="pfp_demo", help="output folder (default ./pfp_demo); reused if it exists")
    p.add_argument("--quick", action="store_true", help="tiny smoke run (debug preset, about 15 s)")
    p.add_argument("--train-minutes", type=positive_float, default=None,
                   help="cap on the training time: training stops at the demo's fixed steps or here "
                        "(default 8, quick 1)")
    p.add_argument("--workers", type=positive_int, default=2, help="collection worker processes (default 2)")
    p.add_argument("--device", default=None, help="cpu, cuda, ... (default: cuda if available)")
    add_threads_argument(p, default=1,
                         help="torch threads (default 1: robust on a shared machine; 0 = torch's default)")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pfp_rl.study.demo import run_demo

    apply_threads(args.threads)
    checked_device(args.device)
    writable_folder(args.out, "--out")
    run_demo(args.out, quick=args.quick, device=args.device, workers=args.workers,
             train_minutes=args.train_minutes, progress=not args.no_progress, threads=None)  # set above
    return 0
