"""Benchmark 2: K sampled futures from one context, one batched call versus K sequential calls.

Candidates, timed interleaved in one process, inference mode, model in eval mode, random latents
drawn from the present distribution:

* ``loop``: K calls of the model on the context (batch 1), one future each (what a user writes);
* ``batched``: one call of the model on the context expanded to K (perception and dynamics K times);
* ``sample_futures``: ``PFPModel.sample_futures(context, K)``: perception, dynamics and the present
  distribution once, the future predictor, decoders and control head once on all K latents.

Goal of issue 7: at K = 8 one batched call >= 5x faster than the loop.

Two bounds put the speedups in context, from figures of the same run:

* ``shared_context_bound``: with p = context / single_call (``PFPModel.encode_context`` —
  perception, dynamics, distributions — against one whole call), sharing the context alone gives
  ``K / (p + K (1 - p))`` (Amdahl's law); more needs each future to get cheaper when batched.
* ``roofline_bound``: the loop's time over ``context + K x future FLOPs / peak``, with the future's
  FLOPs counted by FlopCounterMode and the peak of a 1024^3 float32 matmul timed beside the rest:
  the speedup if every batched future ran at the machine's peak.

    python benchmarks/sampled_futures.py
    python benchmarks/sampled_futures.py --quick --preset debug
"""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import torch
from tensordict.nn import InteractionType, set_interaction_type

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.common import (  # noqa: E402
    base_parser,
    count_flops,
    interleaved,
    matmul_peak_fn,
    parse,
    print_table,
    repeats_of,
    write_json,
)
from pfp_rl import keys  # noqa: E402
from pfp_rl.config import PFPConfig  # noqa: E402
from pfp_rl.data.synthetic import random_batch  # noqa: E402
from pfp_rl.models import build_model  # noqa: E402


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = base_parser(__doc__.splitlines()[0], default_out="sampled_futures.json")
    parser.add_argument("--ks", type=int, nargs="+", default=None, help="numbers of futures (default 1 8 32)")
    args = parse(parser, argv)
    repeats = repeats_of(args)
    ks = args.ks or ([1, 4] if args.quick else [1, 8, 32])
    config = PFPConfig.preset(args.preset)
    torch.manual_seed(0)
    model = build_model(config).eval()
    context = random_batch(config, 1, frames=config.data.past_frames).select(keys.PIXELS, keys.COMMAND)

    def loop(k: int):
        def run() -> None:
            for _ in range(k):
                model(context.clone(False))
        return run

    def batched(k: int):
        def run() -> None:
            model(context.expand(k, *context.batch_size[1:]).clone())
        return run

    def once(k: int):
        def run() -> None:
            model.sample_futures(context[0], k)
        return run

    results: dict[str, Any] = {"preset": args.preset, "ks": ks, "per_k": {}}
    rows = []
    with torch.inference_mode(), set_interaction_type(InteractionType.RANDOM):
        peak_fn = matmul_peak_fn(256 if args.quick else 1024)
        fns = {"context": lambda: model.encode_context(context.clone(False)),
               "single_call": lambda: model(context.clone(False)), "matmul_peak": peak_fn}
        parts = interleaved(fns, repeats=repeats)
        share = parts["context"].median / parts["single_call"].median
        peak = count_flops(peak_fn) / parts["matmul_peak"].median
        future_flops = count_flops(fns["single_call"]) - count_flops(fns["context"])
        results.update(context_timings=parts, context_share=share, peak_flop_per_s=peak,
                       future_flops=future_flops)
        for k in ks:
            timings = interleaved({"loop": loop(k), "batched": batched(k), "sample_futures": once(k)},
                                  repeats=repeats)
            per = {
                "timings": timings,
                "futures_per_s": {name: k / t.median for name, t in timings.items()},
                "batched_speedup": timings["loop"].median / timings["batched"].median,
                "sample_futures_speedup": timings["loop"].median / timings["sample_futures"].median,
                "shared_context_bound": k / (share + k * (1 - share)),
                "roofline_bound": timings["loop"].median / (parts["context"].median + k * future_flops / peak),
            }
            results["per_k"][str(k)] = per
            rows.append({"K": k, "loop_ms": timings["loop"].median * 1e3,
                         "batched_ms": timings["batched"].median * 1e3,
                         "sample_futures_ms": timings["sample_futures"].median * 1e3,
                         "batched_x": per["batched_speedup"], "sample_futures_x": per["sample_futures_speedup"],
                         "shared_context_bound": per["shared_context_bound"],
                         "roofline_bound": per["roofline_bound"],
                         "futures/s": per["futures_per_s"]["sample_futures"]})
    goal_k = "8" if "8" in results["per_k"] else str(ks[-1])
    results["goal"] = {"k": int(goal_k), "speedup_at_least": 5.0,
                       "speedup": results["per_k"][goal_k]["sample_futures_speedup"]}
    results["goal_met"] = results["goal"]["speedup"] >= 5.0
    print_table(f"K futures from one context, preset {args.preset!r}, {repeats} repeats (medians; x = speedup "
                f"over the loop); the context is {100 * share:.0f}% of one call, a future "
                f"{future_flops / 1e9:.2f} GFLOP, peak {peak / 1e9:.0f} GFLOP/s", rows)
    path = write_json(args.out, benchmark="sampled_futures", args=args, results=results)
    print(f"\nwrote {path}")
    return results


if __name__ == "__main__":
    main()
