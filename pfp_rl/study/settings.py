"""What every part of the study shares: its scenarios, seeds and shipped files, :class:`StudySettings`
(the budget), and the log and strict-JSON helpers. It imports no other study module, so
:mod:`pfp_rl.study.run` and the modules it calls (:mod:`pfp_rl.study.outputs`, :mod:`pfp_rl.study.report`,
:mod:`pfp_rl.study.tables`) all read it without an import cycle.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from pfp_rl.config.pfp_config import PFPConfig
from pfp_rl.study.variants import Variant, study_variants

STUDY_SCENARIOS: tuple[str, ...] = ("intersection", "roundabout", "highway")
AMBIGUOUS_SCENARIOS: tuple[str, ...] = ("intersection", "roundabout")
"""Scenarios whose futures branch (routes at junctions): the positives of the entropy AUROC."""
TEST_SEED_OFFSET = 100_000
DRIVE_SEED_OFFSET = 200_000
DEFAULT_CHECKPOINTS: dict[str, str] = {"model": "cpu.pt", "policy": "cpu_policy.pt", "planner": "cpu_planner.pt"}
"""Files under ``pfp_rl/assets/``: the world model (``eval``, ``visualize``, imagined rollouts), the imitation
policy (``drive --policy imitation``, ``imitate``: a model whose control head DAgger trained, docs/DRIVING.md)
and the action-conditioned model the planner needs. A full cpu-preset study writes the first (its best
probabilistic model by M_perception) and the last."""
ASSETS = Path(__file__).resolve().parents[1] / "assets"  # pfp_rl/assets

@dataclass(frozen=True)
class StudySettings:
    """The study's budget: preset, data sizes, training steps, evaluation and driving sizes."""

    preset: str = "cpu"
    steps: int = 500
    """Training steps per variant."""
    batch_size: int | None = None
    """Sequences per training step (default: the preset's)."""
    train_episodes: int = 40
    """Expert episodes per scenario in the training set."""
    test_episodes: int = 12
    """Expert episodes per scenario in the test set (seeds start at seed + TEST_SEED_OFFSET)."""
    test_sequences: int = 64
    """Fixed test windows per scenario."""
    eval_batch_size: int = 16
    num_samples: int = 4
    """Latent samples per test window (best-of-N, DDM)."""
    duration: float | None = None
    """Episode time limit of collection in seconds (default: each scenario's)."""
    metres_per_pixel: float = 0.75
    """One camera scale for every scenario, in collection and in driving (the scenarios' defaults differ:
    highway 1.0, junctions 0.75), as the odometry map is in pixels of one camera."""
    drive_episodes: int = 3
    """Closed-loop episodes per scenario of the expert and the imitation policy."""
    planner_episodes: int = 2
    """Closed-loop episodes per scenario of the planner (about 1 s per decision on 2 CPU cores)."""
    drive_max_steps: int | None = None
    planner_candidates: int = 32
    planner_top_k: int = 4
    planner_optim_steps: int = 2
    seed: int = 0
    workers: int = 2
    """Collection processes."""
    jobs: int = 2
    """Variants trained at the same time, each in its own process (with ``threads`` torch threads)."""
    threads: int | None = None
    """torch threads per process (default: torch's; 1 when ``jobs > 1``). On a busy machine use 1:
    with two threads per process, an oversubscribed CPU made evaluation 8x slower here."""
    time_budget_s: float | None = None
    """Stop starting (and cut, with a checkpoint) training once this invocation has run this long."""
    ship_default: bool = False
    """Copy the best checkpoints into ``pfp_rl/assets/`` (only for a full cpu-preset study)."""
    variants: tuple[str, ...] | None = None
    """Only these variant names (default: all)."""
    quick: bool = False

    def __post_init__(self) -> None:
        known = {v.name for v in study_variants()}
        unknown = sorted(set(self.variants or ()) - known)
        if unknown:
            raise ValueError(f"Unknown study variants {unknown}; expected some of {sorted(known)}.")
        for name in ("steps", "train_episodes", "test_episodes", "test_sequences", "eval_batch_size",
                     "drive_episodes", "planner_episodes", "workers", "jobs"):
            if getattr(self, name) < 1:
                raise ValueError(f"StudySettings.{name} must be >= 1, got {getattr(self, name)}.")
        if self.num_samples < 2:
            raise ValueError(f"StudySettings.num_samples must be >= 2 (DDM compares samples), got {self.num_samples}.")
        if self.ship_default and self.preset != "cpu":
            raise ValueError(f"ship_default ships cpu-preset checkpoints; got preset={self.preset!r}.")

    @staticmethod
    def smoke(**changes: Any) -> StudySettings:
        """A smoke test: debug preset, one or two short episodes per scenario, a few steps."""
        base = dict(preset="debug", steps=4, train_episodes=2, test_episodes=1, test_sequences=4,
                    eval_batch_size=4, num_samples=2, duration=4.0, drive_episodes=1, planner_episodes=1,
                    drive_max_steps=4, jobs=1,
                    planner_candidates=8, planner_top_k=2, planner_optim_steps=1, workers=1, threads=1, quick=True)
        return StudySettings(**{**base, **changes})

    def base_config(self) -> PFPConfig:
        cfg = PFPConfig.preset(self.preset)
        every = max(1, self.steps // 4)
        # Held-out losses once, at the end (the report's numbers come from pfp_rl.evaluation.evaluate).
        train = {"steps": self.steps, "seed": self.seed, "eval_every": self.steps,
                 "checkpoint_every": max(1, min(every, 100)), "log_every": max(1, min(every, 25))}
        if self.batch_size is not None:
            train["batch_size"] = self.batch_size
        return cfg.replace(train=train, data={"metres_per_pixel": self.metres_per_pixel})

    def selected(self) -> list[Variant]:
        variants = study_variants()
        return [v for v in variants if self.variants is None or v.name in self.variants]


def log(message: str) -> None:
    """Print a timestamped study progress line."""
    print(f"[study {time.strftime('%H:%M:%S')}] {message}", flush=True)


def write_json(path: Path, payload: Any) -> None:
    """Write ``payload`` as strict JSON (tensors as lists, paths as strings), atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2, default=_json_default, allow_nan=False))
    os.replace(tmp, path)


def _json_default(value: Any) -> Any:
    if isinstance(value, torch.Tensor):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON-serialisable: {type(value).__name__}")


def finite(value: Any) -> Any:
    """NaN/inf -> None, recursively (strict JSON)."""
    if isinstance(value, float):
        return value if value == value and abs(value) != float("inf") else None
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite(v) for v in value]
    return value


__all__ = ["AMBIGUOUS_SCENARIOS", "ASSETS", "DEFAULT_CHECKPOINTS", "DRIVE_SEED_OFFSET", "STUDY_SCENARIOS",
           "StudySettings", "TEST_SEED_OFFSET", "finite", "log", "write_json"]
