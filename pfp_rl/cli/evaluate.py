"""``pfp-rl eval``: the paper's Tables 1, 2 and 4 for a checkpoint, beside the Repeat-frame and
constant-motion baselines.

Example: ``pfp-rl eval --checkpoint runs/cpu/checkpoints/latest.pt --data data/test --out runs/cpu/eval``
writes ``eval.md`` and ``eval.json`` (per future horizon; sample, mean-latent and best-of-N variants).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from pfp_rl.cli.arguments import add_threads_argument, apply_threads, checked_device, positive_int, writable_folder


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("eval", help="evaluation tables of a checkpoint (Markdown + JSON)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", default=None,
                   help="a checkpoint written by `pfp-rl train` (default: the one shipped in pfp_rl/assets)")
    p.add_argument("--data", nargs="+", default=None, metavar="PATH",
                   help="held-out dataset folders (default: collect 2 held-out intersection episodes)")
    p.add_argument("--out", default=None, help="output folder (default: next to the checkpoint's run, RUN/eval)")
    p.add_argument("--sequences", type=positive_int, default=64, help="held-out sequences to evaluate (default 64)")
    p.add_argument("--samples", type=positive_int, default=4, help="latent samples per sequence, N of best-of-N and DDM")
    p.add_argument("--batch-size", type=positive_int, default=8)
    p.add_argument("--seed", type=int, default=1234, help="which windows and latent samples are drawn (same seed, same report)")
    p.add_argument("--device", default=None, help="cpu, cuda, ... (default: cuda if available)")
    add_threads_argument(p)
    p.set_defaults(func=run)


def default_out(checkpoint: str, name: str = "eval") -> Path:
    """RUN/<name> for a run's checkpoint, ./pfp_<name> for any other file (e.g. the shipped one)."""
    path = Path(checkpoint)
    if path.parent.name == "checkpoints":
        return path.parent.parent / name
    return Path(f"pfp_{name}")


def run(args: argparse.Namespace) -> int:
    from pfp_rl.cli.defaults import checkpoint_or_default, data_or_fresh
    from pfp_rl.training.distributed import default_device
    from pfp_rl.evaluation.evaluate import evaluate_checkpoint, format_markdown, write_report

    apply_threads(args.threads)
    args.device = checked_device(args.device)
    args.checkpoint = checkpoint_or_default(args.checkpoint)
    out = writable_folder(args.out if args.out else default_out(args.checkpoint), "--out")
    data = data_or_fresh(args.data, args.checkpoint, out)
    report = evaluate_checkpoint(args.checkpoint, data, sequences=args.sequences, batch_size=args.batch_size,
                                 num_samples=args.samples, device=args.device or default_device(), seed=args.seed)
    md, js = write_report(report, out)
    print(format_markdown(report, per_horizon=False))
    print(f"wrote {md} and {js}")
    return 0
