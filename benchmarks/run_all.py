"""Run every benchmark of issue 7 and write ``benchmarks/results/*.json`` plus a summary.

The benchmarks run in this process, one after the other (one interpreter start, one torchrl
import), each writing its own JSON; ``summary.json`` collects the goals.

    python benchmarks/run_all.py                       # cpu preset, 7 repeats each
    python benchmarks/run_all.py --quick --preset debug --out-dir /tmp/bench
    python benchmarks/run_all.py --only train_step sampled_futures
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Callable

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from benchmarks import (  # noqa: E402
    collection_speed,
    decision_latency,
    sampled_futures,
    train_step,
    world_model_rollout,
)
from benchmarks.common import RESULTS_DIR, machine_info  # noqa: E402

BENCHMARKS: dict[str, Callable[[list[str] | None], dict[str, Any]]] = {
    "train_step": train_step.main,
    "sampled_futures": sampled_futures.main,
    "world_model_rollout": world_model_rollout.main,
    "decision_latency": decision_latency.main,
    "collection_speed": collection_speed.main,
}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="cpu", choices=("debug", "cpu", "paper"))
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out-dir", type=Path, default=RESULTS_DIR)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--only", nargs="+", choices=tuple(BENCHMARKS), default=list(BENCHMARKS))
    args = parser.parse_args(argv)
    common = ["--preset", args.preset] + (["--quick"] if args.quick else []) + \
             (["--repeats", str(args.repeats)] if args.repeats else []) + \
             (["--threads", str(args.threads)] if args.threads else [])
    summary: dict[str, Any] = {}
    failures = []
    for name in args.only:
        out = args.out_dir / f"{name}.json"
        print(f"\n=== {name} ===", flush=True)
        start = time.perf_counter()
        try:
            summary[name] = BENCHMARKS[name]([*common, "--out", str(out)])
        except Exception as error:  # keep going: one broken benchmark must not hide the others
            failures.append(name)
            summary[name] = {"error": f"{type(error).__name__}: {error}"}
            print(f"{name} failed: {error!r}", file=sys.stderr)
        print(f"({name}: {time.perf_counter() - start:.1f} s)", flush=True)
    (args.out_dir / "summary.json").write_text(json.dumps(
        {"machine": machine_info(), "args": {k: str(v) for k, v in vars(args).items()}, "failed": failures,
         "goals": {n: {"goal_met": r.get("goal_met"), "goal": r.get("goal")} for n, r in summary.items()
                   if isinstance(r, dict) and "goal_met" in r}},
        indent=2, default=str) + "\n")
    if failures:
        raise SystemExit(f"benchmarks failed: {failures}")
    return summary


if __name__ == "__main__":
    main()
