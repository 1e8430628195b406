"""``pfp-rl collect``: expert episodes with bird's-eye labels into a replay buffer on disk.

Examples:
    pfp-rl collect --scenario intersection --episodes 20 --out data/intersection
    # DAgger: the imitation policy of CKPT drives, the expert takes over now and then (pfp_rl.policies.dagger)
    pfp-rl collect --scenario intersection --episodes 20 --seed 60000 --dagger CKPT --out data/dagger_intersection
"""
from __future__ import annotations

import argparse
import time

from pfp_rl.cli.arguments import add_threads_argument, apply_threads, positive_float, positive_int, writable_folder
from pfp_rl.envs.scenarios import SCENARIOS, get_scenario


def _image_size(text: str) -> tuple[int, int]:
    try:
        parts = [int(p) for p in text.lower().replace("x", ",").split(",")]
    except ValueError:
        parts = []
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected H or HxW (e.g. 64 or 64x96), got {text!r}")
    return parts[0], parts[1]


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("collect", help="collect expert driving episodes with labels",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", required=True, help=f"one of {', '.join(SCENARIOS)}")
    p.add_argument("--episodes", type=positive_int, required=True, help="episodes to collect")
    p.add_argument("--out", required=True, help="dataset folder (new, empty, or an existing dataset to append to)")
    p.add_argument("--resolution", type=_image_size, default=(64, 64), help="H or HxW pixels (default 64)")
    p.add_argument("--metres-per-pixel", type=positive_float, default=None, help="view scale (default per scenario)")
    p.add_argument("--frame-rate", type=positive_int, default=5, help="frames per second (default 5, the paper's)")
    p.add_argument("--duration", type=positive_float, default=None, help="episode time limit in s (default: scenario's)")
    p.add_argument("--workers", type=positive_int, default=1, help="worker processes over episodes")
    p.add_argument("--seed", type=int, default=None, help="seed of the first episode (default 0, or continue)")
    p.add_argument("--dagger", metavar="CKPT", default=None,
                   help="DAgger: the imitation policy of this checkpoint drives and the expert takes over now "
                        "and then; each take-over is stored (default: the expert drives throughout)")
    p.add_argument("--policy-frames", type=positive_int, nargs=2, default=(3, 15), metavar=("LO", "HI"),
                   help="with --dagger: frames the policy drives before each take-over, uniform in [LO, HI]")
    p.add_argument("--expert-frames", type=positive_int, default=10,
                   help="with --dagger: frames the expert drives per take-over (default 10)")
    p.add_argument("--takeover-near", type=positive_float, default=None, metavar="METRES",
                   help="with --dagger: the expert also takes over when another vehicle comes this close")
    add_threads_argument(p, help="torch threads of this process (default: torch's; 0 = torch's default); each "
                                 "episode itself runs on one thread, --workers of them side by side")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pfp_rl.data.dataset import collect_expert_data
    from pfp_rl.policies.dagger import DaggerSettings

    apply_threads(args.threads)
    get_scenario(args.scenario)
    writable_folder(args.out, "--out")
    start = time.perf_counter()
    dagger = None if args.dagger is None else DaggerSettings(
        args.dagger, policy_frames=tuple(args.policy_frames), expert_frames=args.expert_frames,
        takeover_radius=args.takeover_near)
    _, manifest = collect_expert_data(
        args.out, args.scenario, args.episodes, seed=args.seed, image_size=args.resolution,
        metres_per_pixel=args.metres_per_pixel, frame_rate=args.frame_rate, duration=args.duration,
        workers=args.workers, progress=not args.no_progress, dagger=dagger,
    )
    print(f"{args.out}: {manifest['episodes']} episodes, {manifest['frames']} frames of {manifest['scenario']} "
          f"at {manifest['frame_rate']} Hz, {manifest['image_size'][0]}x{manifest['image_size'][1]} px "
          f"({time.perf_counter() - start:.1f} s)")
    return 0
