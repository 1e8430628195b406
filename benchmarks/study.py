"""Reproduce the paper's tables on highway-env: a thin entry point to ``pfp-rl study``.

    python benchmarks/study.py --quick     # smoke test (~2 min)
    python benchmarks/study.py             # full cpu-preset study -> docs/RESULTS.md (resumable)

All flags are those of ``pfp-rl study --help``; the logic lives in ``pfp_rl/study/run.py``.
"""
from __future__ import annotations

import argparse
import sys

from pfp_rl.cli import study


def main(argv: list[str] | None = None) -> int:
    # Only the study's own parser: this script does not depend on the other sub-commands.
    parser = argparse.ArgumentParser(prog="benchmarks/study.py")
    study.add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["study", *(sys.argv[1:] if argv is None else argv)])
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
