"""``pfp-rl drive``: closed-loop driving in highway-env with metrics, optionally as GIF videos.

Examples:
    pfp-rl drive --policy expert --scenario intersection --episodes 5
    pfp-rl drive --policy imitation --checkpoint runs/cpu/checkpoints/latest.pt --scenario highway --episodes 10
    pfp-rl drive --policy plan --planner mppi --checkpoint CKPT --scenario roundabout --episodes 3 --video videos/
    pfp-rl drive --policy plan --prior none --checkpoint pfp_rl/assets/cpu_planner.pt   # absolute actions

``--policy plan`` defaults to the shipped forecaster (``pfp_rl/assets/cpu.pt``), whose odometry the candidate
actions drive, correcting the shipped imitation policy (``--prior``, default ``pfp_rl/assets/cpu_policy.pt``).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from pfp_rl.cli.arguments import add_threads_argument, apply_threads, positive_float, positive_int, writable_folder
from pfp_rl.evaluation.drive import POLICIES
from pfp_rl.envs.scenarios import SCENARIOS


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("drive", help="closed-loop driving with collision rate, speed, completion",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", required=True, choices=POLICIES, help="who drives")
    p.add_argument("--checkpoint", default=None,
                   help="trained model for imitation and plan (default: the shipped imitation policy "
                        "pfp_rl/assets/cpu_policy.pt; the shipped forecaster pfp_rl/assets/cpu.pt for plan)")
    p.add_argument("--scenario", default="highway", choices=tuple(SCENARIOS), help="highway-env scenario")
    p.add_argument("--episodes", type=positive_int, default=1, help="episodes (seed, seed + 1, ...)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    p.add_argument("--max-steps", type=positive_int, default=None, help="cap on steps per episode (default: time limit)")
    p.add_argument("--command", dest="high_level_command", default=None, help="fixed high-level command (straight, left, right, u_turn)")
    p.add_argument("--planner", default="cem", choices=("cem", "mppi"), help="planner of --policy plan")
    p.add_argument("--horizon", type=positive_int, default=4, help="planning horizon in frames (default 4)")
    p.add_argument("--candidates", type=positive_int, default=6, help="action sequences per planner iteration (default 6)")
    p.add_argument("--top-k", type=positive_int, default=2, help="elite sequences kept per iteration (default 2)")
    p.add_argument("--optim-steps", type=positive_int, default=1,
                   help="planner iterations per decision (default 1; the defaults fit 200 ms on one CPU core)")
    p.add_argument("--vehicle-motion", action="store_true",
                   help="plan: imagine the other cars at their tracked velocities where the model tracks them "
                        "(decoder.vehicle_motion); off by default: it avoided no collision and costs 35-40 ms per decision")
    p.add_argument("--prior", default=None, metavar="CKPT|none",
                   help="plan: search residuals on this imitation policy's actions and keep its action unless a "
                        "residual imagines a better future (PlanningPolicy's prior; default: the shipped imitation "
                        "policy pfp_rl/assets/cpu_policy.pt); 'none' plans absolute actions")
    p.add_argument("--resolution", type=positive_int, default=64, help="view size without a checkpoint (expert)")
    p.add_argument("--metres-per-pixel", type=positive_float, default=None,
                   help="view scale (default per scenario, as `pfp-rl collect`)")
    p.add_argument("--video", default=None, metavar="DIR", help="write GIFs of the first episodes here")
    p.add_argument("--video-episodes", type=positive_int, default=1, help="how many episodes to film")
    p.add_argument("--output", default=None, metavar="FILE", help="write the table (Markdown) and FILE.json")
    add_threads_argument(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pfp_rl.evaluation.drive import drive, format_table, write_results

    from pfp_rl.cli.defaults import checkpoint_or_default

    apply_threads(args.threads)
    if args.video:
        writable_folder(args.video, "--video")
    if args.output:
        if Path(args.output).is_dir():
            raise ValueError(f"--output {args.output!r} is a folder; pass a file name for the table (e.g. drive.md).")
        writable_folder(Path(args.output).parent, "--output's folder")
    planner_kwargs = {}
    if args.policy != "expert":
        args.checkpoint = checkpoint_or_default(args.checkpoint, "model" if args.policy == "plan" else "policy")
    if args.policy == "plan":
        prior = None if args.prior == "none" else checkpoint_or_default(args.prior, "policy")
        planner_kwargs = dict(horizon=args.horizon, num_candidates=args.candidates, top_k=args.top_k,
                              optim_steps=args.optim_steps, prior=prior, vehicle_motion=args.vehicle_motion)
    elif args.vehicle_motion:
        raise ValueError(f"--vehicle-motion is how a planner imagines the other cars: it needs --policy plan, got --policy "
                         f"{args.policy}.")
    elif args.prior:
        raise ValueError(f"--prior is the imitation policy a planner corrects: it needs --policy plan, got --policy {args.policy}.")
    results = drive(
        args.policy, checkpoint=args.checkpoint, scenario=args.scenario, episodes=args.episodes, seed=args.seed,
        max_steps=args.max_steps, command=args.high_level_command, planner=args.planner,
        image_size=(args.resolution, args.resolution), metres_per_pixel=args.metres_per_pixel, video_dir=args.video,
        video_episodes=args.video_episodes,
        **planner_kwargs,
    )
    print(format_table(results))
    if args.output:
        print(f"wrote {write_results(results, args.output)}")
    return 0
