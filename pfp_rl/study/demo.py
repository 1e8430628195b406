"""The end-to-end demo: collect expert data, train, fit the forecast, evaluate, draw sampled futures.

:func:`run_demo` is ``pfp-rl demo``. Under ``OUT`` it writes::

    OUT/data/<scenario>, OUT/data/test_<scenario>   training and held-out expert datasets
    OUT/run/                                        the world model's training run (checkpoints, logs)
    OUT/forecast/                                   the same model with the ego's control forecast fitted on it
                                                    (pfp-rl fit-forecast)
    OUT/model.pt                                    the demo's model: that one with the shipped model's
                                                    weight-free switches (SHIPPED_DECODER_SWITCHES)
    OUT/run/eval/eval.md, eval.json                 Tables 1, 2 and 4 with the Repeat-frame baseline
    OUT/shipped_eval/eval.md, eval.json             the same for the shipped model, on the same windows
    OUT/run/pictures/sequence_<i>.png, .gif         sampled futures (Figs. 4-5)
    OUT/demo_summary.json                           the stage times and where everything is

Datasets and a finished run already in ``OUT`` are reused, so a second call only redoes what is
missing. The default size takes about 9 minutes on 2 CPU cores; ``quick=True`` is a smoke run of about
15 s on the debug preset (README, "The demo").
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from pfp_rl.config.pfp_config import PFPConfig
from pfp_rl.config.presets import EGO_CLASS, SHIPPED_DECODER_SWITCHES
from pfp_rl.training.checkpoint import export_weights
from pfp_rl.training.forecast_run import ForecastFitSettings

__all__ = ["DemoSize", "DEMO_SIZES", "run_demo"]


@dataclass(frozen=True)
class DemoSize:
    """How much the demo does."""

    preset: str
    episodes: dict[str, int]
    """Training episodes per scenario."""
    test_episodes: dict[str, int]
    steps: int
    """Training steps: a fixed number, so that every run of the demo trains the same model (a time budget
    stopped two runs at 378 and 429 steps, whose M_perception differed by 27 points)."""
    batch_size: int
    pretrain_steps: int
    train_minutes: float
    """A cap for slow machines: training stops after this long even if ``steps`` are not done."""
    eval_sequences: int
    pictures: int
    duration: float | None = None
    """Episode time limit in seconds (None: the scenario's own)."""
    decoder: dict | None = None
    """Decoder options over the preset's (None: the preset's)."""
    forecast: ForecastFitSettings | None = None
    """The fit of the ego's control forecast after training (:mod:`pfp_rl.training.forecast_run`), or None."""


DEMO_SIZES = {
    "full": DemoSize(preset="cpu", episodes={"intersection": 20, "roundabout": 20},
                     test_episodes={"intersection": 4, "roundabout": 4}, steps=400, batch_size=4,
                     pretrain_steps=800, train_minutes=8.0, eval_sequences=32, pictures=3,
                     forecast=ForecastFitSettings(windows=2048, steps=1000)),
    "quick": DemoSize(preset="debug", episodes={"intersection": 1, "roundabout": 1},
                      test_episodes={"intersection": 1}, steps=4, batch_size=2, pretrain_steps=2,
                      train_minutes=1.0, eval_sequences=4, pictures=1, duration=4.0,
                      decoder={"present_path": "warp", "pinned_class": EGO_CLASS, "odometry": True,
                               "odometry_controls": "last"},  # the cpu preset's odometry, which a forecast can read
                      forecast=ForecastFitSettings(members=2, windows=32, steps=5)),
}


def run_demo(out: str | Path = "pfp_demo", *, quick: bool = False, device: str | None = None, workers: int = 2,
             train_minutes: float | None = None, progress: bool = True, threads: int | None = 1) -> dict:
    """Collect, train, fit the forecast (if the size has one), evaluate and visualize; returns (and writes) the
    summary with the stage times.

    Args:
        threads: torch threads of this process (None: torch's default). One is the default because
            on a shared 2-core machine two OpenMP threads that get descheduled made each training
            step about 10x slower (measured: 2.2 s vs 22 s per step while other jobs ran).
    """
    if threads is not None:
        torch.set_num_threads(threads)
    from pfp_rl.evaluation.evaluate import format_markdown
    from pfp_rl.evaluation.pictures import visualize
    from pfp_rl.training.loop import train

    size = DEMO_SIZES["quick" if quick else "full"]
    out = Path(out)
    config = _demo_config(size)
    times: dict[str, float] = {}
    stages = 4 if size.forecast is None else 5

    episodes = f"{sum(size.episodes.values())} + {sum(size.test_episodes.values())} episodes"
    start = _stage(f"1/{stages} collect expert data ({episodes}, {workers} workers)")
    train_paths, test_paths = _collect(out / "data", size, image_size=tuple(config.data.image_size), workers=workers,
                                       progress=progress)
    times["collect"] = time.monotonic() - start

    minutes = train_minutes if train_minutes is not None else size.train_minutes
    start = _stage(f"2/{stages} train the {size.preset} preset (up to {size.steps} steps or {minutes:g} min)")
    run_dir = out / "run"
    ckpt = run_dir / "checkpoints" / "latest.pt"
    result = train(config, data=train_paths, eval_data=test_paths, out=run_dir, device=device,
                   resume=ckpt.exists(), time_budget_s=60 * minutes, progress=progress,
                   eval_sequences=min(8, size.eval_sequences))
    times["train"] = time.monotonic() - start
    world = ckpt
    if size.forecast is not None:
        start = _stage(f"3/{stages} fit the ego's control forecast ({size.forecast.members} x {size.forecast.steps} "
                       f"steps on {size.forecast.windows} windows)")
        ckpt = _fit_forecast(world, train_paths, out / "forecast", size.forecast, device=device, progress=progress)
        times["fit_forecast"] = time.monotonic() - start
    ckpt = export_weights(ckpt, out / "model.pt", decoder=SHIPPED_DECODER_SWITCHES)  # as the shipped model is

    start = _stage(f"{stages - 1}/{stages} evaluate on {size.eval_sequences} held-out sequences")
    report, md, js = _evaluate(ckpt, test_paths, run_dir / "eval", size, device=device)
    shipped = None
    if not quick:  # a few minutes of training are not the shipped hour: show both, on the same windows
        from pfp_rl.study.run import default_checkpoint

        shipped = _evaluate(default_checkpoint("model"), test_paths, out / "shipped_eval", size, device=device)[0]
    times["evaluate"] = time.monotonic() - start

    start = _stage(f"{stages}/{stages} draw {size.pictures} sequences with 3 sampled futures")
    from pfp_rl.data.sources import fixed_batches
    from pfp_rl.training.checkpoint import load_model

    model = load_model(ckpt, device=device)
    batches = fixed_batches(test_paths, model.config, sequences=size.pictures, batch_size=size.pictures, seed=7)
    pictures = visualize(model, batches, run_dir / "pictures", sequences=size.pictures, num_samples=3)
    times["visualize"] = time.monotonic() - start

    summary = {
        "data": [str(p) for p in train_paths], "test_data": [str(p) for p in test_paths],
        "checkpoint": str(ckpt), "world_model": str(world), "steps": result.step, "stopped": result.stopped,
        "eval_markdown": str(md), "eval_json": str(js), "pictures": [str(p) for p in pictures],
        "shipped_eval_markdown": None if shipped is None else str(out / "shipped_eval" / "eval.md"),
        "seconds": {k: round(v, 1) for k, v in times.items()}, "total_seconds": round(sum(times.values()), 1),
        "torch_threads": torch.get_num_threads(),
    }
    (out / "demo_summary.json").write_text(json.dumps(summary, indent=2))
    print("\n" + format_markdown(report, per_horizon=False))
    if shipped is not None:
        print(f"The shipped model ({shipped['checkpoint']}, trained by the README's recipe) on the same "
              f"held-out windows, for comparison (also in {out / 'shipped_eval'}):\n")
        print(format_markdown(shipped, per_horizon=False))
    _print_where(summary, times, run_dir, result)
    return summary


def _demo_config(size: DemoSize) -> PFPConfig:
    """The size's preset with its training steps, batch and pre-training, evaluated 4 times along the way."""
    return PFPConfig.preset(size.preset).replace(decoder=size.decoder or {}, train={
        "steps": size.steps, "batch_size": size.batch_size, "pretrain_steps": size.pretrain_steps,
        "eval_every": max(1, size.steps // 4), "checkpoint_every": max(1, size.steps // 8),
        "log_every": max(1, size.steps // 60)})


def _fit_forecast(world: Path, train_paths: list[Path], out: Path, settings: ForecastFitSettings, *,
                  device: str | None, progress: bool) -> Path:
    """The forecast model's checkpoint: fitted on ``world`` from the training data, or the one already in
    ``out`` when it is newer than ``world`` (a rerun of the demo)."""
    from pfp_rl.training.distributed import default_device
    from pfp_rl.training.forecast_run import describe_fit, fit_forecast_run

    fitted = out / "checkpoints" / "latest.pt"
    if fitted.exists() and fitted.stat().st_mtime >= world.stat().st_mtime:
        return fitted
    summary = fit_forecast_run(world, train_paths, out, settings=settings, device=device or default_device(),
                               progress=progress)
    print(describe_fit(summary))
    return Path(summary["checkpoint"])


def _stage(name: str) -> float:
    print(f"\n== {name} ==", flush=True)
    return time.monotonic()


def _collect(root: Path, size: DemoSize, *, image_size: tuple[int, int], workers: int, progress: bool
             ) -> tuple[list[Path], list[Path]]:
    """The training folders (seeds from 0) and the held-out ones (seeds from 10000), continued if a run
    stopped halfway."""
    from pfp_rl.data.dataset import collect_until

    collect = dict(image_size=image_size, duration=size.duration, workers=workers, progress=progress)
    train_paths = [root / scenario for scenario in size.episodes]
    test_paths = [root / f"test_{scenario}" for scenario in size.test_episodes]
    for path, (scenario, n) in zip(train_paths, size.episodes.items()):
        collect_until(path, scenario, n, seed=0, **collect)
    for path, (scenario, n) in zip(test_paths, size.test_episodes.items()):
        collect_until(path, scenario, n, seed=10_000, **collect)
    return train_paths, test_paths


def _evaluate(checkpoint: Path, test_paths: list[Path], out: Path, size: DemoSize, *, device: str | None
              ) -> tuple[dict, Path, Path]:
    """The report of ``checkpoint`` on the held-out windows, and the Markdown and JSON written to ``out``."""
    from pfp_rl.evaluation.evaluate import evaluate_checkpoint, write_report

    report = evaluate_checkpoint(checkpoint, test_paths, sequences=size.eval_sequences, batch_size=8, num_samples=4,
                                 device=device)
    return (report, *write_report(report, out))


def _print_where(summary: dict, times: dict[str, float], run_dir: Path, result) -> None:
    print("== done ==")
    print("stage times: " + ", ".join(f"{k} {v:.0f} s" for k, v in times.items())
          + f" (total {sum(times.values()) / 60:.1f} min)")
    print(f"data:        {', '.join(summary['data'])}  (held out: {', '.join(summary['test_data'])})")
    print(f"checkpoint:  {summary['checkpoint']}  ({result.step} steps, stopped by {result.stopped})")
    print(f"logs:        {run_dir / 'logs' / 'scalars'}")
    print(f"tables:      {summary['eval_markdown']}  and  {summary['eval_json']}")
    print(f"pictures:    {', '.join(summary['pictures'])}  (+ .gif)")
