"""``pfp-rl params``: parameter counts of each part, next to the paper's (appendix A)."""
from __future__ import annotations

import argparse

from pfp_rl.config import PRESETS, PFPConfig
from pfp_rl.model import build_model, parameter_counts

# Appendix A: "Dynamics and present/future distributions 0.8M, future prediction 3.5M, control 0.7M".
PAPER_COUNTS: dict[str, tuple[tuple[str, ...], float | None]] = {
    # with the present path, the perception's single-frame heads and flow estimator (PWC-Net's stand-in)
    "perception": (("perception", "present_heads", "present_flow"), 25.3e6),
    "dynamics + distributions": (("dynamics", "present", "future"), 0.8e6),
    "future prediction": (("predictor",), 3.5e6),
    "decoders": (("decoders", "rigid_flow"), None),
    "control": (("control",), 0.7e6),
}


def params_table(preset: str) -> str:
    counts = parameter_counts(build_model(PFPConfig.preset(preset)))
    lines = [f"| part ({preset} preset) | pfp_rl | paper |", "|---|---:|---:|"]
    for label, (names, paper) in PAPER_COUNTS.items():
        ours = sum(counts.get(n, 0) for n in names)
        lines.append(f"| {label} | {ours / 1e6:.2f}M | {'-' if paper is None else f'{paper / 1e6:.1f}M'} |")
    lines.append(f"| total | {sum(counts.values()) / 1e6:.2f}M | 30.4M |")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    print(params_table(args.preset))
    return 0


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("params", help="parameter counts per part next to the paper's")
    parser.add_argument("--preset", default="paper", choices=PRESETS)
    parser.set_defaults(func=run)
