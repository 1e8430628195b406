"""``pfp-rl params``: parameter counts of each part, next to the paper's (appendix A).

Our counts are in the unit that fits the preset's total (M from a million on, else k), so the small
presets do not print rows of ``0.00M``; the paper's are in millions.
"""
from __future__ import annotations

import argparse

from pfp_rl.config.parts import PRESETS
from pfp_rl.config.pfp_config import PFPConfig
from pfp_rl.evaluation.markdown import markdown_table
from pfp_rl.models.pfp_model import build_model, parameter_counts

# Appendix A: "Dynamics and present/future distributions 0.8M, future prediction 3.5M, control 0.7M".
PAPER_COUNTS: dict[str, tuple[tuple[str, ...], float | None]] = {
    # with the present path, the perception's single-frame heads and flow estimator (PWC-Net's stand-in)
    "perception": (("perception", "present_heads", "present_flow"), 25.3e6),
    "dynamics + distributions": (("dynamics", "present", "future"), 0.8e6),
    "future prediction": (("predictor",), 3.5e6),
    "decoders": (("decoders", "rigid_flow"), None),
    "control": (("control",), 0.7e6),
}
PAPER_TOTAL = 30.4e6

Unit = tuple[str, float, int]
"""(suffix, size, decimals) of a printed count."""
UNITS: tuple[Unit, ...] = (("M", 1e6, 2), ("k", 1e3, 1), ("", 1.0, 0))
"""Our counts' units, from the largest; a table uses the first whose size its total reaches."""
PAPER_UNIT: Unit = ("M", 1e6, 1)
"""The paper gives its counts in millions, to one decimal."""


def count_unit(total: float) -> Unit:
    """The unit of :data:`UNITS` for a table whose largest count is ``total``.

    Examples:
        >>> count_unit(6.3e6), count_unit(48_000), count_unit(12)
        (('M', 1000000.0, 2), ('k', 1000.0, 1), ('', 1.0, 0))
    """
    return next((unit for unit in UNITS if total >= unit[1]), UNITS[-1])


def format_count(count: float, unit: Unit) -> str:
    """``count`` in ``unit``, e.g. ``format_count(1530, count_unit(48_000)) == '1.5k'``."""
    suffix, size, decimals = unit
    return f"{count / size:.{decimals}f}{suffix}"


def params_table(preset: str) -> str:
    """A Markdown table of the parameters of each part of ``preset``'s model beside the paper's."""
    counts = parameter_counts(build_model(PFPConfig.preset(preset)))
    ours = {label: sum(counts.get(n, 0) for n in names) for label, (names, _) in PAPER_COUNTS.items()}
    total = sum(counts.values())
    unit = count_unit(total)
    rows = [[label, format_count(ours[label], unit), "-" if paper is None else format_count(paper, PAPER_UNIT)]
            for label, (_, paper) in PAPER_COUNTS.items()]
    rows.append(["total", format_count(total, unit), format_count(PAPER_TOTAL, PAPER_UNIT)])
    return markdown_table([f"part ({preset} preset)", "pfp_rl", "paper"], rows)


def run(args: argparse.Namespace) -> int:
    print(params_table(args.preset))
    return 0


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("params", help="parameter counts per part next to the paper's",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="paper", choices=PRESETS)
    parser.set_defaults(func=run)
