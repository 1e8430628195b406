"""Collect expert driving transitions from highway-env with a torchrl Collector into a replay buffer.

The expert ego (IDM/MOBIL with commands) drives itself and writes the action it applied, so the
collector's policy is irrelevant (None: random actions, ignored). Each stored frame has the bird's-eye
"pixels", the labels, "speed", "steering", "command", "action" and ("collector", "traj_ids"), the
episode id that a SliceSampler cuts sequences by (see 02_conditional_imitation.py).

    python examples/01_collect_with_collector.py --scenario intersection --frames 400 --out data/rb

The views default to the cpu preset's 64x64 pixels, those of the shipped model that example 02 builds on.
"""
from __future__ import annotations

import argparse
import time

from torchrl.collectors import Collector
from torchrl.data import LazyMemmapStorage, ReplayBuffer

from pfp_rl import PFPConfig
from pfp_rl.envs import make_highway_env


def main(argv: list[str] | None = None) -> ReplayBuffer:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", default="intersection",
                        help="highway, merge, racetrack, intersection or roundabout (default intersection, "
                        "which the shipped model was trained on)")
    parser.add_argument("--frames", type=int, default=200, help="frames to collect")
    parser.add_argument("--preset", default="cpu", help="model preset whose image size the views use (default cpu: "
                        "the shipped model's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="data/expert_rb", help="where the replay buffer is saved")
    args = parser.parse_args(argv)

    image_size = PFPConfig.preset(args.preset).data.image_size

    def make_env():
        return make_highway_env(args.scenario, image_size=image_size, expert=True, seed=args.seed)

    per_batch = min(args.frames, 100)
    total = -(-args.frames // per_batch) * per_batch  # whole batches
    buffer = ReplayBuffer(storage=LazyMemmapStorage(total))
    collector = Collector(make_env, policy=None, frames_per_batch=per_batch, total_frames=total,
                          replay_buffer=buffer)
    start = time.perf_counter()
    for _ in collector:  # the collector extends the buffer itself
        pass
    collector.shutdown()
    elapsed = time.perf_counter() - start
    episodes = buffer[:]["collector", "traj_ids"].unique().numel()
    buffer[:].memmap(args.out)  # a memory-mapped TensorDict: TensorDict.load_memmap(args.out)
    print(f"{len(buffer)} frames of {episodes} episode(s) in {elapsed:.1f} s ({len(buffer) / elapsed:.0f} frames/s) "
          f"-> {args.out}")
    return buffer


if __name__ == "__main__":
    main()
