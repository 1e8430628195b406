"""Frames per second of expert collection with labels vs plain highway-env stepping.

Both run in the same process on the same scenario, seeds and frame rate:
  plain   — highway-env's own env (its default observation), stepped with a constant action;
  labels  — our expert episode: expert ego, bird's-eye pixels, segmentation, depth, flow, through
            the torchrl env and into the stored frame layout (what `pfp-rl collect` does per worker).

Usage: python benchmarks/collection_speed.py [--scenario intersection] [--frames 200] [--size 64]
"""
from __future__ import annotations

import argparse
import time
import warnings

import gymnasium as gym
import numpy as np

from pfp_rl.data import collect_episode
from pfp_rl.envs.scenarios import get_scenario


def plain_fps(scenario: str, frames: int, frame_rate: int) -> float:
    spec = get_scenario(scenario)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import highway_env  # noqa: F401

        from pfp_rl.envs.scenarios import _register_continuous_envs

        _register_continuous_envs()
        env = gym.make(spec.env_id, config={"action": {"type": "ContinuousAction"}, "policy_frequency": frame_rate,
                                            **spec.config})
    done, n, seed = True, 0, 0
    start = time.perf_counter()
    while n < frames:
        if done:
            env.reset(seed=seed)
            seed += 1
        *_, terminated, truncated, _ = env.step(np.zeros(2, np.float32))
        done = terminated or truncated
        n += 1
    return n / (time.perf_counter() - start)


def labelled_fps(scenario: str, frames: int, frame_rate: int, size: int) -> float:
    n, seed = 0, 0
    start = time.perf_counter()
    while n < frames:
        n += collect_episode(scenario, seed, image_size=(size, size), frame_rate=frame_rate).shape[0]
        seed += 1
    return n / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", default="intersection")
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--frame-rate", type=int, default=5)
    args = parser.parse_args()
    labelled_fps(args.scenario, 10, args.frame_rate, args.size)  # warm-up: imports, caches
    plain = plain_fps(args.scenario, args.frames, args.frame_rate)
    labels = labelled_fps(args.scenario, args.frames, args.frame_rate, args.size)
    print(f"{args.scenario} at {args.frame_rate} Hz, {args.size}x{args.size}:")
    print(f"  plain highway-env stepping : {plain:7.1f} frames/s")
    print(f"  expert + labels (ours)     : {labels:7.1f} frames/s  ({100 * (1 - labels / plain):+.0f}% cost)")


if __name__ == "__main__":
    main()
