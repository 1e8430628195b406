"""Shared helpers of the benchmarks: interleaved timing, FLOP counting, machine peaks, tables, JSON.

The machine is shared and noisy, so no figure is an absolute time on its own: every benchmark times
the things it compares *in the same process, interleaved* (repeat r runs each candidate once, in a
rotated order) and reports ratios of medians over the repeats. A burst of load from another process
then slows all candidates of that repeat alike instead of biasing one.

Examples:
    >>> import torch
    >>> timings = interleaved({"a": lambda: torch.ones(8).sum(), "b": lambda: torch.ones(8).prod()},
    ...                       repeats=3, min_time=0.0)
    >>> sorted(timings)
    ['a', 'b']
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from pfp_rl.study.machine import machine_info

RESULTS_DIR = Path(__file__).resolve().parent / "results"


@dataclass
class Timing:
    """Seconds per call of one candidate: median and spread over the repeats."""

    median: float
    q25: float
    q75: float
    minimum: float
    repeats: int
    calls_per_repeat: int

    @property
    def rate(self) -> float:
        """Calls per second at the median."""
        return 1.0 / self.median

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


def _calibrate(fn: Callable[[], Any], min_time: float) -> int:
    """How many calls make one timed sample last at least ``min_time`` seconds (timer resolution)."""
    start = time.perf_counter()
    fn()
    once = time.perf_counter() - start
    if once <= 0 or once >= min_time:
        return 1
    return max(1, min(10_000, int(min_time / once) + 1))


def interleaved(
    fns: dict[str, Callable[[], Any]], *, repeats: int, warmup: int = 1, min_time: float = 0.02
) -> dict[str, Timing]:
    """Time several callables side by side: each repeat runs every candidate once, order rotated.

    Args:
        fns: name -> zero-argument callable.
        repeats: timed samples per candidate; the median is reported.
        warmup: untimed calls of each candidate first (allocator, oneDNN primitive caches).
        min_time: fast callables are called several times per sample so a sample lasts this long.

    Returns:
        name -> :class:`Timing` in seconds per single call.
    """
    names = list(fns)
    for name in names:
        for _ in range(warmup):
            fns[name]()
    inner = {name: _calibrate(fns[name], min_time) for name in names}
    samples: dict[str, list[float]] = {name: [] for name in names}
    for r in range(repeats):
        order = names[r % len(names):] + names[: r % len(names)]
        for name in order:
            fn, n = fns[name], inner[name]
            start = time.perf_counter()
            for _ in range(n):
                fn()
            samples[name].append((time.perf_counter() - start) / n)
    out = {}
    for name in names:
        s = sorted(samples[name])
        # "inclusive": quartiles stay inside the samples (the default extrapolates below 0 for few repeats)
        q = statistics.quantiles(s, n=4, method="inclusive") if len(s) >= 2 else [s[0]] * 3
        out[name] = Timing(median=statistics.median(s), q25=q[0], q75=q[2], minimum=s[0], repeats=len(s),
                           calls_per_repeat=inner[name])
    return out


def count_flops(fn: Callable[[], Any]) -> int:
    """FLOPs of one call of ``fn``, as counted by ``torch.utils.flop_counter.FlopCounterMode``.

    It counts matmuls and convolutions (forward and backward), not element-wise ops, which is the
    usual convention and what the peaks below measure.
    """
    with FlopCounterMode(display=False) as counter:
        fn()
    return int(counter.get_total_flops())


def parameter_count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


# Machine peaks --------------------------------------------------------------------------------


def matmul_peak_fn(size: int = 1024) -> Callable[[], Any]:
    """A square float32 matmul, the best case for the CPU's FMA units."""
    a, b = torch.randn(size, size), torch.randn(size, size)
    out = torch.empty(size, size)
    return lambda: torch.mm(a, b, out=out)


def conv_peak_fn(*, batch: int, in_channels: int, out_channels: int | None = None, size: int, kernel: int = 3,
                 stride: int = 1, backward: bool = True, channels_last: bool = False) -> Callable[[], Any]:
    """A 2D convolution of the given shape, forward (+ backward): the peak for convs of that shape."""
    conv = nn.Conv2d(in_channels, out_channels or in_channels, kernel, stride=stride, padding=kernel // 2,
                     bias=False)
    x = torch.randn(batch, in_channels, size, size, requires_grad=backward)
    if channels_last:
        conv = conv.to(memory_format=torch.channels_last)
        x = x.detach().to(memory_format=torch.channels_last).requires_grad_(backward)

    def run() -> None:
        y = conv(x)
        if backward:
            y.backward(torch.ones_like(y))

    return run


# Output ---------------------------------------------------------------------------------------


def base_parser(description: str, *, default_out: str) -> argparse.ArgumentParser:
    """The flags every benchmark takes: --preset, --repeats, --quick, --out, --threads."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--preset", default="cpu", choices=("debug", "cpu", "paper"),
                        help="model config preset (default: cpu)")
    parser.add_argument("--repeats", type=int, default=None,
                        help="timed repeats per candidate; the median is reported (default: 7, --quick: 2)")
    parser.add_argument("--quick", action="store_true",
                        help="tiny sizes and 2 repeats: a smoke run, not a measurement")
    parser.add_argument("--out", type=Path, default=RESULTS_DIR / default_out, help="JSON file to write")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch.set_num_threads for the run (default: torch's; 1 on a shared machine)")
    return parser


def parse(parser: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace:
    """Parse a benchmark's flags and apply ``--threads``."""
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    return args


def repeats_of(args: argparse.Namespace) -> int:
    return args.repeats if args.repeats is not None else (2 if args.quick else 7)


def _jsonable(value: Any) -> Any:
    if isinstance(value, Timing):
        return value.to_dict()
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (torch.Size,)):
        return list(value)
    if isinstance(value, float) and value != value:  # NaN is not JSON
        return None
    return value


def write_json(path: Path, *, benchmark: str, args: argparse.Namespace, results: dict[str, Any]) -> Path:
    """Write ``results`` with the command line, flags and machine description; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "benchmark": benchmark,
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "machine": machine_info(),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "results": _jsonable(results),
    }
    path.write_text(json.dumps(payload, indent=2) + "\n")
    return path


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        if value == 0 or 1e-3 <= abs(value) < 1e5:
            return f"{value:.3g}" if abs(value) < 100 else f"{value:.1f}"
        return f"{value:.3e}"
    return str(value)


def print_table(title: str, rows: list[dict[str, Any]], columns: list[str] | None = None) -> None:
    """A plain-text table, one dict per row."""
    if not rows:
        print(f"\n{title}: (no rows)")
        return
    columns = columns or list(rows[0])
    cells = [[_fmt(row.get(c, "")) for c in columns] for row in rows]
    widths = [max(len(c), *(len(r[i]) for r in cells)) for i, c in enumerate(columns)]
    print(f"\n{title}")
    print("  ".join(c.ljust(w) for c, w in zip(columns, widths)))
    print("  ".join("-" * w for w in widths))
    for r in cells:
        print("  ".join(v.ljust(w) for v, w in zip(r, widths)))
