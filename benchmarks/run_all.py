"""Run every benchmark of issue 7 and write ``benchmarks/results/*.json`` plus a summary.

Our benchmarks run in this process, one after the other (one interpreter start, one torchrl
import); ``collection_speed.py`` (the data benchmark) runs as a subprocess and its printed figures
are parsed into ``collection_speed.json``.

    python benchmarks/run_all.py                       # cpu preset, 7 repeats each
    python benchmarks/run_all.py --quick --preset debug --out-dir /tmp/bench
    python benchmarks/run_all.py --only train_step sampled_futures
"""
from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from benchmarks import decision_latency, sampled_futures, train_step, world_model_rollout  # noqa: E402
from benchmarks.common import RESULTS_DIR, machine_info  # noqa: E402

BENCHMARKS: dict[str, Callable[[list[str] | None], dict[str, Any]]] = {
    "train_step": train_step.main,
    "sampled_futures": sampled_futures.main,
    "world_model_rollout": world_model_rollout.main,
    "decision_latency": decision_latency.main,
}
ALL = (*BENCHMARKS, "collection_speed")


def run_collection_speed(out: Path, *, quick: bool) -> dict[str, Any]:
    """Run benchmarks/collection_speed.py in a subprocess and parse its two frames/s figures."""
    argv = [sys.executable, str(HERE / "collection_speed.py")] + (["--frames", "20", "--size", "32"] if quick else [])
    start = time.perf_counter()
    proc = subprocess.run(argv, capture_output=True, text=True, cwd=HERE.parent,
                          env={**__import__("os").environ, "PYTHONPATH": str(HERE.parent)})
    print(proc.stdout)
    if proc.returncode != 0:
        print(proc.stderr[-2000:], file=sys.stderr)
    figures = dict(re.findall(r"(plain highway-env stepping|expert \+ labels \(ours\))\s*:\s*([0-9.]+)", proc.stdout))
    plain = float(figures["plain highway-env stepping"]) if "plain highway-env stepping" in figures else None
    labels = float(figures["expert + labels (ours)"]) if "expert + labels (ours)" in figures else None
    results = {
        "plain_frames_per_s": plain,
        "labelled_frames_per_s": labels,
        "labelled_over_plain": labels / plain if plain and labels else None,
        "returncode": proc.returncode,
        "seconds": time.perf_counter() - start,
    }
    payload = {"benchmark": "collection_speed", "command": " ".join(Path(a).name if i == 0 else a
                                                                      for i, a in enumerate(argv)),
               "machine": machine_info(), "time": time.strftime("%Y-%m-%dT%H:%M:%S"), "results": results,
               "stdout": proc.stdout}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(payload, indent=2) + "\n")
    return results


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="cpu", choices=("debug", "cpu", "paper"))
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out-dir", type=Path, default=RESULTS_DIR)
    parser.add_argument("--only", nargs="+", choices=ALL, default=list(ALL))
    args = parser.parse_args(argv)
    common = ["--preset", args.preset] + (["--quick"] if args.quick else []) + \
             (["--repeats", str(args.repeats)] if args.repeats else [])
    summary: dict[str, Any] = {}
    failures = []
    for name in args.only:
        out = args.out_dir / f"{name}.json"
        print(f"\n=== {name} ===", flush=True)
        start = time.perf_counter()
        try:
            if name == "collection_speed":
                summary[name] = run_collection_speed(out, quick=args.quick)
            else:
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
