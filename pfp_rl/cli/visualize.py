"""``pfp-rl visualize``: pictures of K sampled futures per sequence (the paper's Figs. 4-5).

Example: ``pfp-rl visualize --checkpoint runs/cpu/checkpoints/latest.pt --data data/test --out runs/cpu/pictures``
writes ``sequence_<i>.png`` and ``sequence_<i>.gif``.
"""
from __future__ import annotations

import argparse

from pfp_rl.cli.arguments import add_threads_argument, apply_threads, checked_device, positive_int, writable_folder
from pfp_rl.cli.evaluate import default_out


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("visualize", help="PNG / GIF pictures of sampled futures",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", default=None,
                   help="a checkpoint written by `pfp-rl train` (default: the one shipped in pfp_rl/assets)")
    p.add_argument("--data", nargs="+", default=None, metavar="PATH",
                   help="dataset folders to draw sequences from (default: collect 2 held-out intersection episodes)")
    p.add_argument("--out", default=None, help="output folder (default RUN/pictures)")
    p.add_argument("--sequences", type=positive_int, default=3, help="sequences to draw (default 3)")
    p.add_argument("--samples", type=positive_int, default=3, help="futures sampled per sequence (default 3)")
    p.add_argument("--seed", type=int, default=7, help="which windows are drawn")
    p.add_argument("--no-gif", action="store_true", help="PNG only")
    p.add_argument("--no-baseline", action="store_true",
                   help="leave out the row of the constant-motion baseline's future segmentation")
    p.add_argument("--device", default=None)
    add_threads_argument(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pfp_rl.training.checkpoint import load_model
    from pfp_rl.cli.defaults import checkpoint_or_default, data_or_fresh
    from pfp_rl.training.distributed import default_device
    from pfp_rl.data.sources import fixed_batches
    from pfp_rl.evaluation.pictures import visualize

    apply_threads(args.threads)
    args.device = checked_device(args.device)
    args.checkpoint = checkpoint_or_default(args.checkpoint)
    out = writable_folder(args.out if args.out else default_out(args.checkpoint, "pictures"), "--out")
    data = data_or_fresh(args.data, args.checkpoint, out)
    model = load_model(args.checkpoint, device=args.device or default_device())
    batches = fixed_batches(data, model.config, sequences=args.sequences, batch_size=args.sequences, seed=args.seed)
    paths = visualize(model, batches, out, sequences=args.sequences, num_samples=args.samples, gif=not args.no_gif,
                      baseline=not args.no_baseline)
    for path in paths:
        print(path)
    return 0
