"""Benchmark 1: one training step (PFPLoss forward + backward + Adam) against the machine's own peak.

Timed side by side in one process, interleaved: the training step, a large float32 matmul (the
CPU's FMA peak) and a 2D convolution, forward + backward, of the shape that carries most of the
step's convolution FLOPs (the peak *for convolutions like ours*; its channels-last variant too, the
better of the two counts). FLOPs are counted with ``torch.utils.flop_counter.FlopCounterMode``
(matmuls and convolutions, forward and backward), so FLOP/s of the step and of the peaks compare
like with like. Goal of issue 7: the step at >= 50% of the conv peak. ``--compile`` adds the step
with :func:`pfp_rl.training.compile.compile_model` (its compilation time is reported, not timed as a step).
As in the recipe, a preset that pre-trains perception steps with it frozen; ``perception_forward`` times
the frozen perception's forward pass on the step's frames, the most a cache of its features could save
(issue 11), reported as its share of the step.

    python benchmarks/train_step.py                 # cpu preset, 7 repeats
    python benchmarks/train_step.py --compile       # + torch.compile (minutes of compiling on CPU)
    python benchmarks/train_step.py --quick --preset debug
"""
from __future__ import annotations

import collections
import sys
import time
from pathlib import Path
from typing import Any, Callable

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.common import (  # noqa: E402
    base_parser,
    conv_peak_fn,
    count_flops,
    interleaved,
    matmul_peak_fn,
    parameter_count,
    parse,
    print_table,
    repeats_of,
    write_json,
)
from pfp_rl import keys  # noqa: E402
from pfp_rl.config import PFPConfig  # noqa: E402
from pfp_rl.data.synthetic import random_batch  # noqa: E402
from pfp_rl.models import build_model  # noqa: E402
from pfp_rl.objectives import PFPLoss  # noqa: E402
from pfp_rl.training.compile import compile_model  # noqa: E402


def make_step(config: PFPConfig, batch_size: int, *, compiled: bool = False) -> tuple[Callable[[], Any], nn.Module]:
    """A closure running one full optimisation step on a fixed random batch (``compiled``: torch.compile'd networks)."""
    torch.manual_seed(config.train.seed)
    model = build_model(config)
    if config.train.pretrain_steps > 0:  # the recipe trains on a frozen, pre-trained perception
        model.freeze_perception()
    if compiled:
        compile_model(model)
    loss_fn = PFPLoss.from_config(model, config)
    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=config.train.lr)
    batch = random_batch(config, batch_size)

    def step() -> None:
        losses = loss_fn(batch)
        total = sum(losses.values())
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        optimizer.step()

    return step, model


def make_perception_forward(config: PFPConfig, model: nn.Module, batch_size: int) -> Callable[[], Any]:
    """A closure running the perception encoder's forward pass, without gradients, on a batch's S frames."""
    pixels = random_batch(config, batch_size)[keys.PIXELS]
    perception = model.parts["perception"]

    def forward() -> None:
        with torch.no_grad():
            perception(pixels)

    return forward


def dominant_conv_shape(step: Callable[[], Any], model: nn.Module) -> dict[str, int]:
    """The Conv2d input shape carrying the most forward FLOPs in one step (summed over calls)."""
    flops: collections.Counter = collections.Counter()
    handles = []

    def hook(module: nn.Conv2d, inputs: tuple[torch.Tensor, ...], output: torch.Tensor) -> None:
        x = inputs[0]
        key = (x.shape[0], module.in_channels, module.out_channels, x.shape[-1], module.kernel_size[0],
               module.stride[0])
        k = module.kernel_size[0] * module.kernel_size[1] * module.in_channels // module.groups
        flops[key] += 2 * output.numel() * k

    for m in model.modules():
        if isinstance(m, nn.Conv2d) and m.kernel_size[0] == m.kernel_size[1] and m.groups == 1:
            handles.append(m.register_forward_hook(hook))
    try:
        step()
    finally:
        for h in handles:
            h.remove()
    (batch, c_in, c_out, size, kernel, stride), _ = flops.most_common(1)[0]
    return dict(batch=batch, in_channels=c_in, out_channels=c_out, size=size, kernel=kernel, stride=stride)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = base_parser(__doc__.splitlines()[0], default_out="train_step.json")
    parser.add_argument("--batch-size", type=int, default=None, help="default: the preset's train.batch_size")
    parser.add_argument("--compile", action="store_true",
                        help="also time the step with pfp_rl.training.compile.compile_model (compiling takes minutes)")
    args = parse(parser, argv)
    repeats = repeats_of(args)
    config = PFPConfig.preset(args.preset)
    batch_size = args.batch_size or (2 if args.quick else config.train.batch_size)

    step, model = make_step(config, batch_size)
    step_flops = count_flops(step)
    conv = dominant_conv_shape(step, model)
    mm_size = 256 if args.quick else 1024
    candidates: dict[str, Callable[[], Any]] = {
        "train_step": step,
        "matmul_peak": matmul_peak_fn(mm_size),
        "conv_peak": conv_peak_fn(**conv),
        "conv_peak_channels_last": conv_peak_fn(**conv, channels_last=True),
        "perception_forward": make_perception_forward(config, model, batch_size),
    }
    flops = {name: count_flops(fn) for name, fn in candidates.items() if name != "train_step"}
    flops["train_step"] = step_flops
    compile_s = None
    if args.compile:
        compiled_step, _ = make_step(config, batch_size, compiled=True)
        start = time.perf_counter()
        compiled_step()  # compiles
        compile_s = time.perf_counter() - start
        candidates["train_step_compiled"] = compiled_step
        flops["train_step_compiled"] = step_flops
    timings = interleaved(candidates, repeats=repeats, warmup=1)

    rate = {name: flops[name] / timings[name].median for name in candidates}
    conv_peak = max(rate["conv_peak"], rate["conv_peak_channels_last"])
    results: dict[str, Any] = {
        "preset": args.preset,
        "batch_size": batch_size,
        "parameters": parameter_count(model),
        "flops_per_step": step_flops,
        "flops_per_sequence": step_flops / batch_size,
        "conv_peak_shape": conv,
        "matmul_peak_size": mm_size,
        "timings": timings,
        "flop_per_s": rate,
        "matmul_peak_flop_per_s": rate["matmul_peak"],
        "conv_peak_flop_per_s": conv_peak,
        "compile_s": compile_s,
        "perception_forward_of_step": timings["perception_forward"].median / timings["train_step"].median,
    }
    rows = []
    for name in candidates:
        t = timings[name]
        row = {"candidate": name, "ms": t.median * 1e3, "iqr_ms": (t.q75 - t.q25) * 1e3,
               "GFLOP": flops[name] / 1e9, "GFLOP/s": rate[name] / 1e9,
               "of_matmul_peak": rate[name] / rate["matmul_peak"], "of_conv_peak": rate[name] / conv_peak}
        if name.startswith("train_step"):
            row["seq/s"] = batch_size / t.median
            results[f"{name}_sequences_per_s"] = batch_size / t.median
            results[f"{name}_of_matmul_peak"] = rate[name] / rate["matmul_peak"]
            results[f"{name}_of_conv_peak"] = rate[name] / conv_peak
        rows.append(row)
    results["goal_of_conv_peak"] = 0.5
    results["goal_met"] = results["train_step_of_conv_peak"] >= 0.5
    print_table(
        f"Training step, preset {args.preset!r}, batch {batch_size}, {repeats} repeats (medians); conv peak shape {conv}",
        rows, ["candidate", "ms", "iqr_ms", "seq/s", "GFLOP", "GFLOP/s", "of_matmul_peak", "of_conv_peak"],
    )
    print(f"\nperception forward / training step: {results['perception_forward_of_step']:.2f} "
          "(the most a cache of the frozen perception's features could save)")
    path = write_json(args.out, benchmark="train_step", args=args, results=results)
    print(f"\nwrote {path}")
    return results


if __name__ == "__main__":
    main()
