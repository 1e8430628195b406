"""``pfp-rl eval``: the paper's Tables 1, 2 and 4 for a checkpoint, with the Repeat-frame baseline.

Example: ``pfp-rl eval --checkpoint runs/cpu/checkpoints/latest.pt --data data/test --out runs/cpu/eval``
writes ``eval.md`` and ``eval.json`` (per future horizon; sample, mean-latent and best-of-N variants).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("eval", help="evaluation tables of a checkpoint (Markdown + JSON)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, help="a checkpoint written by `pfp-rl train`")
    p.add_argument("--data", nargs="+", required=True, metavar="PATH", help="held-out dataset folders")
    p.add_argument("--out", default=None, help="output folder (default: next to the checkpoint's run, RUN/eval)")
    p.add_argument("--sequences", type=int, default=64, help="held-out sequences to evaluate (default 64)")
    p.add_argument("--samples", type=int, default=4, help="latent samples per sequence, N of best-of-N and DDM")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--seed", type=int, default=1234, help="which windows are drawn")
    p.add_argument("--device", default=None, help="cpu, cuda, ... (default: cuda if available)")
    p.set_defaults(func=run)


def default_out(checkpoint: str) -> Path:
    path = Path(checkpoint)
    run = path.parent.parent if path.parent.name == "checkpoints" else path.parent
    return run / "eval"


def run(args: argparse.Namespace) -> int:
    from pfp_rl.checkpoint import CheckpointError
    from pfp_rl.distributed import default_device
    from pfp_rl.evaluate import evaluate_checkpoint, format_markdown, write_report

    try:
        report = evaluate_checkpoint(args.checkpoint, list(args.data), sequences=args.sequences,
                                     batch_size=args.batch_size, num_samples=args.samples,
                                     device=args.device or default_device(), seed=args.seed)
    except (ValueError, FileNotFoundError, CheckpointError) as err:
        print(f"pfp-rl eval: error: {err}", file=sys.stderr)
        return 2
    md, js = write_report(report, args.out or default_out(args.checkpoint))
    print(format_markdown(report, per_horizon=False))
    print(f"wrote {md} and {js}")
    return 0
