"""``pfp-rl study``: reproduce the paper's tables on highway-env (collect, train every variant, evaluate).

Examples:
    pfp-rl study --quick                              # smoke test, about 40 s, writes runs/study-quick/RESULTS.md
    pfp-rl study                                      # the full cpu-preset study -> docs/RESULTS.md
    pfp-rl study --steps 200 --time-budget 3600       # a smaller budget; rerun the same command to resume
"""
from __future__ import annotations

import argparse
import shlex
import sys

from pfp_rl.cli.arguments import add_threads_argument, non_negative_int, positive_float, positive_int
from pfp_rl.config.parts import PRESETS


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("study", help="the paper's tables on highway-env, beside the paper's numbers",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true",
                   help="smoke test: debug preset, 2 short episodes per scenario, 4 steps (about 40 s)")
    p.add_argument("--out", default=None, help="study folder (default runs/study, --quick: runs/study-quick)")
    p.add_argument("--report", default=None,
                   help="Markdown report, JSON beside it (default docs/RESULTS.md, --quick: OUT/RESULTS.md)")
    p.add_argument("--preset", default=None, choices=PRESETS, help="model preset (default cpu, --quick: debug)")
    p.add_argument("--steps", type=positive_int, default=None, help="training steps per variant (default 500)")
    p.add_argument("--batch-size", type=positive_int, default=None, help="sequences per step (default: the preset's)")
    p.add_argument("--episodes", type=positive_int, default=None, help="training episodes per scenario (default 40)")
    p.add_argument("--test-episodes", type=positive_int, default=None, help="test episodes per scenario (default 12)")
    p.add_argument("--test-sequences", type=positive_int, default=None, help="test windows per scenario (default 64)")
    p.add_argument("--drive-episodes", type=non_negative_int, default=None,
                   help="closed-loop episodes per scenario of the expert and the imitation policy (default 3)")
    p.add_argument("--planner-episodes", type=non_negative_int, default=None,
                   help="closed-loop episodes per scenario of the planner (default 2)")
    p.add_argument("--time-budget", type=positive_float, default=None, metavar="SECONDS",
                   help="stop (with checkpoints, a partial report) once this invocation has run this long")
    p.add_argument("--variants", nargs="+", default=None, metavar="NAME", help="only these variants")
    p.add_argument("--seed", type=int, default=None, help="training seed and first data seed (default 0)")
    p.add_argument("--workers", type=positive_int, default=None, help="collection processes (default 2)")
    p.add_argument("--jobs", type=positive_int, default=None,
                   help="variants trained at once, one process each with --threads torch threads "
                        "(default 2, --quick: 1)")
    add_threads_argument(p, help="torch threads per process (default: torch's, 1 with --jobs > 1; 0 = torch's "
                                 "default); use 1 on a busy machine")
    p.add_argument("--no-ship", action="store_true",
                   help="do not copy the best checkpoints into pfp_rl/assets/ (default: ship them after a full "
                        "cpu-preset study)")
    p.add_argument("--list", action="store_true", help="list the variants and exit")
    p.set_defaults(func=run)


def settings_from_args(args: argparse.Namespace):
    from pfp_rl.study.run import StudySettings

    changes = {k: v for k, v in dict(
        preset=args.preset, steps=args.steps, batch_size=args.batch_size, train_episodes=args.episodes,
        test_episodes=args.test_episodes, test_sequences=args.test_sequences, drive_episodes=args.drive_episodes,
        planner_episodes=args.planner_episodes, time_budget_s=args.time_budget, seed=args.seed, workers=args.workers,
        jobs=args.jobs, threads=args.threads or None,
        variants=tuple(args.variants) if args.variants else None,
    ).items() if v is not None}
    if args.quick:
        return StudySettings.smoke(**changes)
    full = not args.no_ship and changes.get("preset", "cpu") == "cpu" and not args.variants
    return StudySettings(**changes, ship_default=full)


def run(args: argparse.Namespace) -> int:
    from pfp_rl.study.run import run_study, study_variants

    if args.list:
        for v in study_variants():
            print(f"{v.name:22s} {v.label:40s} {v.overrides}")
        return 0
    settings = settings_from_args(args)
    out = args.out or ("runs/study-quick" if args.quick else "runs/study")
    report = args.report or (None if args.quick else "docs/RESULTS.md")
    argv = sys.argv[1:]
    argv = argv[argv.index("study") + 1:] if "study" in argv else argv
    command = " ".join(["pfp-rl study", *(shlex.quote(a) for a in argv)])
    run_study(settings, out=out, report=report, command=command)
    return 0
