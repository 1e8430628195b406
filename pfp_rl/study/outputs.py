"""What a finished study produces besides its tables: closed-loop driving, pictures, shipped checkpoints.

Called by :func:`pfp_rl.study.run.run_study` once its variants are trained and evaluated; ``done`` maps
each finished variant's name to its ``done.json`` record.
"""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Callable

import pfp_rl.study.settings as study
from pfp_rl.study.settings import DRIVE_SEED_OFFSET, STUDY_SCENARIOS, StudySettings, finite, log, write_json

__all__ = ["best_imitation", "best_model", "make_figures", "m_perception_of", "run_driving", "ship_checkpoints"]


def _best(done: dict[str, dict], names: list[str], score: Callable[[dict], float | None], *, lower: bool) -> str | None:
    scored = [(score(done[n]), n) for n in names if n in done and score(done[n]) is not None]
    if not scored:
        return None
    return (min(scored) if lower else max(scored))[1]


def m_perception_of(record: dict) -> float | None:
    """The M_perception (one sample, mean over horizons) of a variant's evaluation record."""
    return record["eval"]["perception"]["sample"]["mean"].get("m_perception")


def _control_mae(record: dict) -> float | None:
    control = record["eval"]["control"]
    values = [control["steering"][0], control["speed"][0]]
    return None if any(v is None for v in values) else sum(values)


def best_imitation(done: dict[str, dict]) -> str | None:
    """The variant with the lowest balanced steering + speed MAE (Table 4) drives by imitation."""
    return _best(done, [n for n in done if n != "planner"], _control_mae, lower=True)


def best_model(done: dict[str, dict]) -> str | None:
    """The probabilistic variant (not the planner's) with the highest M_perception (Table 1)."""
    names = [n for n, r in done.items() if r["config"]["distribution"]["probabilistic"] and n != "planner"]
    return _best(done, names, m_perception_of, lower=False)


def run_driving(settings: StudySettings, out: Path, done: dict[str, dict]) -> dict[str, dict]:
    """Closed-loop driving of the expert, the best imitation policy and the planner; cached on disk."""
    from pfp_rl.evaluation.drive import drive, summarize

    jobs = {"expert": None, "imitation": best_imitation(done), "plan": "planner" if "planner" in done else None}
    results: dict[str, dict] = {}
    for policy, variant in jobs.items():
        path = out / "drive" / f"{policy}.json"
        if path.exists():
            cached = json.loads(path.read_text())
            if cached.get("variant") == variant:
                results[policy] = cached
                continue
        if policy != "expert" and variant is None:
            continue
        start = time.monotonic()
        episodes = settings.planner_episodes if policy == "plan" else settings.drive_episodes
        log(f"driving: {policy}{f' ({variant})' if variant else ''}, {episodes} episode(s) per scenario")
        checkpoint = done[variant]["checkpoint"] if variant else None
        planner_kwargs = {}
        if policy == "plan":
            planner_kwargs = dict(num_candidates=settings.planner_candidates, top_k=settings.planner_top_k,
                                  optim_steps=settings.planner_optim_steps)
        per_scenario = {}
        for scenario in STUDY_SCENARIOS:
            runs = drive(policy, checkpoint=checkpoint, scenario=scenario, episodes=episodes,
                         seed=settings.seed + DRIVE_SEED_OFFSET, max_steps=settings.drive_max_steps,
                         image_size=tuple(settings.base_config().data.image_size),
                         metres_per_pixel=settings.metres_per_pixel, **planner_kwargs)
            per_scenario[scenario] = {"summary": summarize(runs), "episodes": [dataclasses.asdict(e) for e in runs]}
        results[policy] = finite({"policy": policy, "variant": variant, "scenarios": per_scenario,
                                   "seconds": time.monotonic() - start})
        write_json(path, results[policy])
    return results


def ship_checkpoints(done: dict[str, dict]) -> dict[str, str]:
    """Weights-only copies of the best model and the planner's model in ``pfp_rl/assets/``."""
    from pfp_rl.training.checkpoint import load_model, save_checkpoint

    shipped = {}
    for role, variant in (("model", best_model(done)), ("planner", "planner" if "planner" in done else None)):
        if variant is None:
            continue
        model = load_model(done[variant]["checkpoint"])
        path = study.ASSETS / study.DEFAULT_CHECKPOINTS[role]  # looked up at call time (tests move ASSETS)
        save_checkpoint(path, model=model, step=done[variant]["train"]["step"], rng=False,
                        extra={"study_variant": variant})
        path.chmod(0o644)  # save_checkpoint's temporary file is private (0600); package data must be readable
        shipped[role] = f"pfp_rl/assets/{path.name} ({variant}, {path.stat().st_size / 1e6:.1f} MB)"
        log(f"shipped {shipped[role]}")
    return shipped


def make_figures(report_dir: Path, done: dict[str, dict], batches: dict[str, list], *,
                 num_samples: int = 3) -> list[str]:
    """Sampled futures of the best model at the intersection test windows where its samples differ most."""
    import torch

    from pfp_rl.training.checkpoint import load_model
    from pfp_rl.training.loop import sample_diversity
    from pfp_rl.evaluation.pictures import visualize

    variant = best_model(done)
    if variant is None:
        return []
    model = load_model(done[variant]["checkpoint"])
    windows = [b[i : i + 1] for b in batches["intersection"] for i in range(b.shape[0])]
    torch.manual_seed(0)
    scores = [sample_diversity(model, w, samples=num_samples)["sample_diversity"] for w in windows]
    order = sorted(range(len(windows)), key=lambda i: -scores[i])[:2]
    chosen = torch.cat([windows[i] for i in order])
    out_dir = report_dir / "figures" / "study_intersection"
    paths = visualize(model, [chosen], out_dir, sequences=len(order), num_samples=num_samples)
    log(f"figures: {variant}, intersection windows with sample diversity "
         f"{', '.join(f'{scores[i]:.3f}' for i in order)} -> {out_dir}")
    return [{"path": str(p), "variant": variant, "sample_diversity": scores[i], "num_samples": num_samples}
            for p, i in zip(paths, order)]
