"""Benchmark 4: frames per second of expert collection with labels vs plain highway-env stepping.

Per scenario, both candidates run interleaved in one process on the same seeds and frame rate, each
timed sample covering ``--frames`` frames (medians over repeats):

* ``plain``: highway-env's own env with its default observation, stepped with a constant action;
* ``labels``: our expert episode (:func:`pfp_rl.data.dataset.collect_episode`): expert ego, bird's-eye
  pixels, segmentation, depth and flow through the torchrl env, into the stored frame layout
  (what ``pfp-rl collect`` does per worker).

Reported: frames/s of both and ``labels / plain`` (issue 3 asked for labels to cost < 30%).
``--preset`` is unused (no model runs here); the image size is ``--size``.

    python benchmarks/collection_speed.py
    python benchmarks/collection_speed.py --quick
"""
from __future__ import annotations

import sys
import warnings
from pathlib import Path
from typing import Any, Callable

import gymnasium as gym
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.common import base_parser, interleaved, parse, print_table, repeats_of, write_json  # noqa: E402
from pfp_rl.data.dataset import collect_episode  # noqa: E402
from pfp_rl.envs.scenarios import SCENARIOS, get_scenario  # noqa: E402

DEFAULT_SCENARIOS = ("highway", "intersection", "roundabout")


def plain_stepper(scenario: str, frames: int, frame_rate: int) -> Callable[[], int]:
    """A callable stepping highway-env's own env ``frames`` times (resetting on episode ends)."""
    spec = get_scenario(scenario)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import highway_env  # noqa: F401

        from pfp_rl.envs.scenarios import _register_continuous_envs

        _register_continuous_envs()
        env = gym.make(spec.env_id, config={"action": {"type": "ContinuousAction"}, "policy_frequency": frame_rate,
                                            **spec.config})
    state = {"done": True, "seed": 0}

    def run() -> int:
        for _ in range(frames):
            if state["done"]:
                env.reset(seed=state["seed"])
                state["seed"] += 1
            *_, terminated, truncated, _ = env.step(np.zeros(2, np.float32))
            state["done"] = terminated or truncated
        return frames

    return run


def labelled_collector(scenario: str, frames: int, frame_rate: int, size: int) -> Callable[[], int]:
    """A callable collecting expert episodes with labels until ``frames`` frames are stored."""
    state = {"seed": 0}

    def run() -> int:
        n = 0
        while n < frames:
            n += collect_episode(scenario, state["seed"], image_size=(size, size), frame_rate=frame_rate).shape[0]
            state["seed"] += 1
        return n

    return run


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = base_parser(__doc__.splitlines()[0], default_out="collection_speed.json")
    parser.add_argument("--scenarios", nargs="+", default=None, choices=tuple(SCENARIOS),
                        help=f"default {' '.join(DEFAULT_SCENARIOS)} (--quick: highway)")
    parser.add_argument("--frames", type=int, default=None, help="frames per timed sample (default 100, --quick 10)")
    parser.add_argument("--size", type=int, default=None, help="image size (default 64, --quick 32)")
    parser.add_argument("--frame-rate", type=int, default=5, help="policy frequency, Hz")
    args = parse(parser, argv)
    repeats = repeats_of(args)
    scenarios = args.scenarios or (["highway"] if args.quick else list(DEFAULT_SCENARIOS))
    frames = args.frames or (10 if args.quick else 100)
    size = args.size or (32 if args.quick else 64)
    results: dict[str, Any] = {"frames_per_sample": frames, "image_size": size, "frame_rate": args.frame_rate,
                               "per_scenario": {}}
    rows = []
    for scenario in scenarios:
        fns = {"plain": plain_stepper(scenario, frames, args.frame_rate),
               "labels": labelled_collector(scenario, frames, args.frame_rate, size)}
        # A sample of the labelled collector can run past `frames` (whole episodes), so time per frame.
        counted: dict[str, list[int]] = {name: [] for name in fns}

        def counting(name: str) -> Callable[[], None]:
            return lambda: counted[name].append(fns[name]())

        timings = interleaved({name: counting(name) for name in fns}, repeats=repeats, min_time=0.0)
        per_sample = {name: float(np.mean(counted[name])) for name in fns}
        fps = {name: per_sample[name] / timings[name].median for name in fns}
        results["per_scenario"][scenario] = {
            "timings": timings, "frames_per_call": per_sample, "frames_per_s": fps,
            "labels_over_plain": fps["labels"] / fps["plain"],
        }
        for name in fns:
            rows.append({"scenario": scenario, "candidate": name, "frames/s": fps[name],
                         "labels/plain": fps["labels"] / fps["plain"] if name == "labels" else ""})
    ratios = [r["labels_over_plain"] for r in results["per_scenario"].values()]
    results["goal"] = {"labels_cost_below": 0.3, "worst_labels_over_plain": min(ratios)}
    results["goal_met"] = min(ratios) > 0.7
    print_table(f"Collection at {args.frame_rate} Hz, {size}x{size}, {frames} frames per sample, {repeats} repeats "
                "(medians)", rows)
    path = write_json(args.out, benchmark="collection_speed", args=args, results=results)
    print(f"\nwrote {path}")
    return results


if __name__ == "__main__":
    main()
