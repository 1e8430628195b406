"""The ``pfp-rl`` command: one sub-command per module of this package.

Each sub-command lives in ``pfp_rl/cli/<name>.py`` and defines ``add_parser(subparsers)``, which
registers its parser and sets ``func`` to the function that runs it. Errors become exit codes in one
place, :func:`pfp_rl.cli.errors.run_reporting_errors` (2: bad input, 3: a diverged training run).
"""
from __future__ import annotations

import argparse
import importlib
import logging

SUBCOMMANDS: tuple[str, ...] = ("params", "collect", "drive", "study", "train", "imitate", "forecast", "evaluate",
                               "visualize", "demo")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pfp-rl",
        description="Probabilistic future prediction for driving (Hu et al., ECCV 2020) on highway-env, "
        "as TorchRL modules.",
    )
    subparsers = parser.add_subparsers(dest="subcommand", metavar="COMMAND")
    for name in SUBCOMMANDS:
        importlib.import_module(f"pfp_rl.cli.{name}").add_parser(subparsers)
    return parser


def subcommand_parsers() -> dict[str, argparse.ArgumentParser]:
    """Each sub-command's parser by the name typed after ``pfp-rl`` (``eval``, not ``evaluate``)."""
    subparsers = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return dict(subparsers.choices)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # torchrl logs an INFO line for every replay-buffer storage it opens; keep the progress readable.
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    if args.subcommand is None:
        parser.print_help()
        return 0
    from pfp_rl.cli.errors import run_reporting_errors

    return run_reporting_errors(args.subcommand, lambda: args.func(args))
