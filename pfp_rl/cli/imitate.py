"""``pfp-rl imitate``: fine-tune a checkpoint's control head on expert (and DAgger) data, the world model frozen.

Only the control head changes (:mod:`pfp_rl.policies.imitation_training`), so the world model's predictions stay exactly
those of CKPT. One DAgger round is a ``collect --dagger`` and an ``imitate`` on everything so far:

Examples:
    pfp-rl collect --scenario intersection --episodes 20 --seed 60000 --dagger pfp_rl/assets/cpu_policy.pt --out data/dagger1
    pfp-rl imitate --checkpoint pfp_rl/assets/cpu_policy.pt --data data/intersection data/dagger1 --steps 1000 --out runs/dagger1
    pfp-rl drive --policy imitation --checkpoint runs/dagger1/checkpoints/latest.pt --scenario intersection --episodes 8
"""
from __future__ import annotations

import argparse
import json

from pfp_rl.cli.arguments import add_threads_argument, apply_threads, positive_float, positive_int, writable_folder


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("imitate", help="fine-tune the control head by conditional imitation (DAgger rounds)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", default=None,
                   help="the model to start from (default: the shipped imitation policy, pfp_rl/assets/cpu_policy.pt)")
    p.add_argument("--data", nargs="+", required=True, metavar="PATH", help="expert and DAgger dataset folders")
    p.add_argument("--eval-data", nargs="+", default=None, metavar="PATH",
                   help="held-out folders: the control loss before and after")
    p.add_argument("--out", required=True, help="run folder: writes OUT/checkpoints/latest.pt and OUT/summary.json")
    p.add_argument("--set", action="append", default=[], metavar="control.FIELD=VALUE",
                   help="a new control head with this control config change (e.g. control.pool_size=4), trained "
                        "from scratch; only control.* fields: the world model stays CKPT's")
    p.add_argument("--steps", type=positive_int, default=1000, help="Adam steps on the control head (default 1000)")
    p.add_argument("--batch-size", type=positive_int, default=None, help="windows per step (default: the preset's)")
    p.add_argument("--lr", type=positive_float, default=1e-3, help="Adam learning rate (default 1e-3)")
    p.add_argument("--seed", type=int, default=0)
    add_threads_argument(p)
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pfp_rl.cli.defaults import checkpoint_or_default
    from pfp_rl.cli.train import parse_overrides
    from pfp_rl.policies.imitation_training import fit_control_head, with_new_control_head
    from pfp_rl.training.checkpoint import load_model, save_checkpoint

    apply_threads(args.threads)
    out = writable_folder(args.out, "--out")
    checkpoint = checkpoint_or_default(args.checkpoint, "policy")
    model = load_model(checkpoint)
    if args.set:
        not_control = [item for item in args.set if not item.startswith("control.")]
        if not_control:
            raise ValueError(f"imitate --set changes the control head only (control.FIELD=VALUE), got {not_control}.")
        changed = parse_overrides(model.config, args.set).control
        model = with_new_control_head(model, **{f: getattr(changed, f) for f in changed.__dataclass_fields__})
    result = fit_control_head(model, args.data, steps=args.steps, batch_size=args.batch_size, lr=args.lr,
                              seed=args.seed, eval_data=args.eval_data, progress=not args.no_progress)
    path = save_checkpoint(out / "checkpoints" / "latest.pt", model=model, step=args.steps, rng=False,
                           extra={"perception_frozen": model.perception_frozen, "imitation_from": str(checkpoint)})
    summary = {"checkpoint": str(path), "started_from": str(checkpoint), "data": list(args.data),
               "steps": result.steps, "train_loss_start": result.train_loss_start,
               "train_loss_end": result.train_loss_end, "heldout_loss_before": result.heldout_loss_before,
               "heldout_loss_after": result.heldout_loss_after}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    held = "" if result.heldout_loss_before is None else \
        f"; held-out {result.heldout_loss_before:.3f} -> {result.heldout_loss_after:.3f}"
    print(f"control loss {result.train_loss_start:.3f} -> {result.train_loss_end:.3f} over {result.steps} steps"
          f"{held}; wrote {path}")
    return 0
