"""The paper's tables on highway-env: collect data, train every variant, evaluate, write the report.

:func:`run_study` is what ``pfp-rl study`` and ``benchmarks/study.py`` run. It

1. collects an expert training set and a held-out test set on disjoint seeds, one dataset per
   scenario of ``STUDY_SCENARIOS`` (intersection, roundabout, highway; :mod:`pfp_rl.data.dataset`);
2. trains each :class:`Variant` of :func:`study_variants` (:func:`pfp_rl.training.loop.train`) on the mixed
   training sets (:class:`pfp_rl.data.sampling.SequenceSampler`);
3. evaluates it on fixed test windows (:func:`pfp_rl.evaluation.evaluate.evaluate`: Tables 1, 2, 4) and records
   the present distribution's entropy per test window with its scenario, for the AUROC of section 5.2;
4. drives the best imitation policy and the planner closed-loop next to the expert
   (:func:`pfp_rl.evaluation.drive.drive`);
5. renders ``RESULTS.md`` and ``RESULTS.json`` beside the paper's numbers (:mod:`pfp_rl.study.tables`,
   :mod:`pfp_rl.study.report`); driving, pictures and shipped checkpoints are in
   :mod:`pfp_rl.study.outputs`.

Everything lands under one study folder::

    OUT/study.json                        settings, data sizes, machine, one entry per invocation
    OUT/data/{train,test}/<scenario>/     expert datasets (pfp_rl.data.dataset)
    OUT/perception/perception.pt          the perception pre-trained once for every variant
    OUT/runs/<variant>/                   a pfp_rl.training.loop run folder, plus done.json when evaluated
    OUT/drive/<policy>.json               closed-loop results
    OUT/figures/                          sampled futures

It is resumable at every level: collection continues after the last finished episode, a variant
with a ``done.json`` is skipped, a variant killed mid-training resumes from its latest checkpoint,
and a driving result on disk is kept. The report is rendered from what is on disk after every
variant, so a partial study still writes one, marked partial.

Examples:
    >>> settings = StudySettings.smoke()
    >>> [v.name for v in study_variants()][:3]
    ['temporal_block-prob', 'static', 'temporal_block-det']
    >>> run_study(settings, out="runs/study-quick")  # doctest: +SKIP
"""
from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import torch

import pfp_rl.study.settings as study_settings
from pfp_rl import keys
from pfp_rl.config.pfp_config import PFPConfig
from pfp_rl.study.machine import machine_info
from pfp_rl.study.settings import (
    DEFAULT_CHECKPOINTS,
    STUDY_SCENARIOS,
    TEST_SEED_OFFSET,
    StudySettings,
    finite,
    log,
    write_json,
)
from pfp_rl.study.variants import Variant, study_variants

__all__ = [
    "STUDY_SCENARIOS", "Variant", "StudySettings", "study_variants", "run_study", "load_results",
    "DEFAULT_CHECKPOINTS", "default_checkpoint",
]

# Data ------------------------------------------------------------------------------------------


def _collect(path: Path, scenario: str, episodes: int, *, seed: int, settings: StudySettings,
             image_size: tuple[int, int]) -> dict:
    """The dataset at ``path`` with at least ``episodes`` episodes; continues an interrupted one."""
    from pfp_rl.data.dataset import MANIFEST, collect_until, read_manifest

    if (path / MANIFEST).exists():
        have = read_manifest(path)["episodes"]
        if have < episodes:
            log(f"  {path}: {have}/{episodes} episodes, continuing")
    elif path.exists():  # killed before its first episode was written: nothing to keep
        shutil.rmtree(path)
    return collect_until(path, scenario, episodes, seed=seed, image_size=image_size, duration=settings.duration,
                         metres_per_pixel=settings.metres_per_pixel, workers=settings.workers, progress=False)


def prepare_data(settings: StudySettings, root: Path, config: PFPConfig) -> dict[str, dict[str, dict]]:
    """Collect (or reuse) the train and test sets: ``{"train"|"test": {scenario: manifest}}``."""
    sizes = {"train": (settings.train_episodes, settings.seed), "test": (settings.test_episodes,
                                                                          settings.seed + TEST_SEED_OFFSET)}
    out: dict[str, dict[str, dict]] = {}
    for split, (episodes, seed) in sizes.items():
        out[split] = {}
        for scenario in STUDY_SCENARIOS:
            start = time.monotonic()
            manifest = _collect(root / split / scenario, scenario, episodes, seed=seed, settings=settings,
                                image_size=tuple(config.data.image_size))
            log(f"  {split}/{scenario}: {manifest['episodes']} episodes, {manifest['frames']} frames, seeds "
                 f"{min(manifest['seeds'])}..{max(manifest['seeds'])} ({time.monotonic() - start:.0f} s)")
            out[split][scenario] = {k: manifest[k] for k in ("episodes", "frames", "seeds", "metres_per_pixel",
                                                               "frame_rate", "image_size")}
    return out


def fixed_test_windows(root: Path, config: PFPConfig, settings: StudySettings) -> dict[str, list]:
    """The fixed test windows of each scenario (uniform, reproducible from the study seed)."""
    from pfp_rl.data.sources import fixed_batches

    return {scenario: fixed_batches([root / "test" / scenario], config, sequences=settings.test_sequences,
                                    batch_size=settings.eval_batch_size, seed=settings.seed + 1234)
            for scenario in STUDY_SCENARIOS}


# One variant ------------------------------------------------------------------------------------


@torch.no_grad()
def entropy_records(model, batches: dict[str, list]) -> list[dict[str, Any]]:
    """Per test window: its scenario, whether it is straight lane keeping, the present entropy."""
    from tensordict.nn import InteractionType, set_interaction_type

    from pfp_rl.envs.expert import STRAIGHT
    from pfp_rl.evaluation.metrics import differential_entropy

    present = model.with_latent_source("present").eval()
    records = []
    for scenario, scenario_batches in batches.items():
        for batch in scenario_batches:
            with set_interaction_type(InteractionType.DETERMINISTIC):
                out = present(batch.clone(False))
            entropy = differential_entropy(out.get(keys.PRESENT_SCALE)).tolist()
            straight = (batch.get(keys.MANOEUVRE) == STRAIGHT).all(-1).tolist()
            records += [{"scenario": scenario, "straight": bool(s), "entropy": float(e)}
                        for s, e in zip(straight, entropy)]
    return records


def shared_perception(settings: StudySettings, *, data_root: Path, out: Path) -> Path | None:
    """Pre-train the perception once, for every variant: ``OUT/perception/perception.pt`` (None without
    pre-training).

    The paper's perception encoders are pre-trained once and frozen for every model it compares, and
    every variant of the study has the same perception and decoders, so one pre-training serves all;
    each variant then starts from it (:func:`pfp_rl.training.checkpoint.load_perception`). Resumable: an
    existing file is reused.
    """
    from pfp_rl.data.sampling import SequenceSampler
    from pfp_rl.data.sources import open_datasets
    from pfp_rl.models.pfp_model import build_model
    from pfp_rl.training.checkpoint import PERCEPTION_CHECKPOINT, save_perception
    from pfp_rl.training.pretrain import pretrain_perception

    config = settings.base_config()
    path = out / "perception" / PERCEPTION_CHECKPOINT
    if config.train.pretrain_steps == 0 or path.exists():
        return path if path.exists() else None
    torch.manual_seed(config.train.seed)
    model = build_model(config)
    datasets = open_datasets([data_root / "train" / s for s in STUDY_SCENARIOS], config)
    source = SequenceSampler(datasets, sequence_length=config.data.sequence_length,
                             batch_size=config.train.batch_size, present_index=config.data.present_index)
    pretrain_perception(model, source, steps=config.train.pretrain_steps, lr=config.train.lr,
                        grad_clip=config.train.grad_clip)
    return save_perception(path, model, pretrain_steps=config.train.pretrain_steps)


def run_variant(variant: Variant, settings: StudySettings, *, data_root: Path, run_dir: Path,
                batches: dict[str, list], time_budget_s: float | None) -> dict | None:
    """Train (or resume) and evaluate one variant; its ``done.json`` payload, or None if cut short."""
    from pfp_rl.data.sampling import SequenceSampler
    from pfp_rl.data.sources import open_datasets
    from pfp_rl.evaluation.evaluate import evaluate
    from pfp_rl.models.pfp_model import parameter_counts
    from pfp_rl.training.checkpoint import PERCEPTION_CHECKPOINT, load_model
    from pfp_rl.training.loop import train

    config = variant.config(settings.base_config())
    ckpt = run_dir / "checkpoints" / "latest.pt"
    summary_path = run_dir / "train_summary.json"
    start = time.monotonic()
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else None
    if summary is None or summary.get("stopped") != "steps" or summary.get("step", 0) < config.train.steps:
        datasets = open_datasets([data_root / "train" / s for s in STUDY_SCENARIOS], config)
        source = SequenceSampler(datasets, sequence_length=config.data.sequence_length,
                                 batch_size=config.train.batch_size, present_index=config.data.present_index)
        # A small fixed held-out batch for train's periodic losses and latent-collapse alarms.
        held_out = [torch.cat([batches[scenario][0][:4] for scenario in STUDY_SCENARIOS])]
        perception = data_root.parent / "perception" / PERCEPTION_CHECKPOINT
        result = train(config, sample=source, eval_batches=held_out, out=run_dir, resume=ckpt.exists(),
                       time_budget_s=time_budget_s, tensorboard=False,
                       perception_from=perception if perception.exists() else None,
                       progress=settings.jobs == 1 and not settings.quick and sys.stderr.isatty())
        summary = dataclasses.asdict(result)
        if result.stopped != "steps":
            return None
    train_s = time.monotonic() - start
    model = load_model(ckpt)
    start = time.monotonic()
    all_batches = [b for scenario in STUDY_SCENARIOS for b in batches[scenario]]
    evaluation = evaluate(model, all_batches, num_samples=settings.num_samples)
    entropy = entropy_records(model, batches) if config.distribution.probabilistic else []
    eval_s = time.monotonic() - start
    return finite({
        "variant": variant.name, "label": variant.label, "overrides": variant.overrides,
        "config": config.to_dict(), "parameters": sum(parameter_counts(model).values()),
        "train": {k: summary.get(k) for k in ("step", "stopped", "losses", "eval", "seconds")},
        "eval": evaluation, "entropy": entropy,
        "seconds": {"train": train_s, "eval": eval_s}, "torch_threads": torch.get_num_threads(),
        "jobs": settings.jobs, "checkpoint": str(ckpt),
    })


# Shipped checkpoints ------------------------------------------------------------------------


def default_checkpoint(role: str = "model") -> Path:
    """The checkpoint shipped in ``pfp_rl/assets/`` for ``role`` ("model", "policy" or "planner",
    :data:`~pfp_rl.study.settings.DEFAULT_CHECKPOINTS`)."""
    if role not in DEFAULT_CHECKPOINTS:
        raise ValueError(f"Unknown default checkpoint {role!r}; expected one of {tuple(DEFAULT_CHECKPOINTS)}.")
    path = study_settings.ASSETS / DEFAULT_CHECKPOINTS[role]  # looked up at call time (tests move ASSETS)
    if not path.is_file():
        raise FileNotFoundError(
            f"No default {role} checkpoint at {path}: this install ships none. Pass --checkpoint CKPT, or write "
            f"it with the full cpu-preset study (`pfp-rl study`), which copies its best model there."
        )
    return path


def _exit_with_parent() -> None:
    """End this worker when the study process dies, so a killed study leaves no orphan writing checkpoints."""
    import threading

    parent = os.getppid()

    def watch() -> None:
        while True:
            time.sleep(2)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


def _variant_job(name: str, settings: StudySettings, out: str, deadline: float | None,
                 batches: dict[str, list] | None) -> tuple[str, str, dict | None]:
    """Train and evaluate one variant and write its ``done.json``: (name, status, record).

    Status: "done", "budget" (the deadline passed before it started), "cut" (stopped by the deadline
    mid-training, checkpoint kept) or an error message. Runs in-process or in a worker process (then
    with ``settings.threads`` or 1 torch thread, and the test windows rebuilt from disk).
    """
    out_path = Path(out)
    if batches is None:  # in a worker process
        _exit_with_parent()
        torch.set_num_threads(settings.threads or 1)
        batches = fixed_test_windows(out_path / "data", settings.base_config(), settings)
    left = None if deadline is None else deadline - time.time()
    if left is not None and left <= 0:
        return name, "budget", None
    if settings.jobs > 1:
        log(f"{name}: training {settings.steps} steps, then evaluating")
    variant = next(v for v in study_variants() if v.name == name)
    run_dir = out_path / "runs" / name
    try:
        record = run_variant(variant, settings, data_root=out_path / "data", run_dir=run_dir, batches=batches,
                             time_budget_s=left)
    except Exception as err:  # noqa: BLE001 - one broken variant must not lose the others
        import traceback

        traceback.print_exc()
        return name, f"{type(err).__name__}: {err}", None
    if record is None:
        return name, "cut", None
    write_json(run_dir / "done.json", record)
    return name, "done", record


# The study --------------------------------------------------------------------------------------


def load_results(out: str | Path) -> dict[str, Any]:
    """Everything the report shows, read back from a study folder."""
    out = Path(out)
    meta = json.loads((out / "study.json").read_text()) if (out / "study.json").exists() else {}
    done = {}
    for variant in study_variants():
        path = out / "runs" / variant.name / "done.json"
        if path.exists():
            done[variant.name] = json.loads(path.read_text())
            # Relative to this folder, so a study moved or resumed from another directory still finds it.
            done[variant.name]["checkpoint"] = str(path.parent / "checkpoints" / "latest.pt")
    drive = {p.stem: json.loads(p.read_text()) for p in sorted((out / "drive").glob("*.json"))} \
        if (out / "drive").exists() else {}
    return {"study": meta, "variants": done, "drive": drive}


def _write_report(out: Path, report: Path, *, partial: bool, notes: list[str]) -> None:
    from pfp_rl.study.report import render_report
    from pfp_rl.study.tables import results_json

    results = load_results(out)
    results["study"]["notes"] = notes
    report.parent.mkdir(parents=True, exist_ok=True)
    report.write_text(render_report(results, partial=partial, report_dir=str(report.parent)))
    write_json(report.with_suffix(".json"), finite(results_json(results, partial=partial)))


def run_study(settings: StudySettings, *, out: str | Path, report: str | Path | None = None,
              command: str | None = None) -> dict[str, Any]:
    """Run (or resume) the study in ``out``; returns :func:`load_results` of the finished parts.

    Args:
        settings: the budget (see :class:`StudySettings`).
        out: the study folder.
        report: where to write the Markdown report (and ``.json`` beside it); default ``OUT/RESULTS.md``.
        command: the command line to record in the report.
    """
    out = Path(out)
    report = Path(report) if report is not None else out / "RESULTS.md"
    start = time.monotonic()
    if settings.threads is not None:
        torch.set_num_threads(settings.threads)
    _warn_if_busy()
    variants = settings.selected()
    meta = _StudyLog(out / "study.json", settings, variants, command, start)
    log(f"{len(variants)} variants, preset {settings.preset}, {settings.steps} steps each, out {out}")
    batches = _prepare(settings, out, meta)
    deadline = None if settings.time_budget_s is None else time.time() + settings.time_budget_s - (time.monotonic() - start)
    notes: list[str] = []
    partial = _train_variants(settings, out, variants, batches, deadline, meta=meta, notes=notes, report=report)
    done = load_results(out)["variants"]
    missing = [v.name for v in variants if v.name not in done]
    if not partial and not missing:
        _after_the_tables(settings, out, report, done, batches, meta=meta, notes=notes)
    partial = partial or bool(missing)
    meta.save()
    _write_report(out, report, partial=partial, notes=notes)
    log(f"{'PARTIAL ' if partial else ''}report: {report} (+ {report.with_suffix('.json').name}); "
         f"{time.monotonic() - start:.0f} s this invocation")
    return load_results(out)


def _warn_if_busy() -> None:
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0
    if load > 1 and torch.get_num_threads() > 1:
        log(f"warning: the machine is busy (load average {load:.1f}); with {torch.get_num_threads()} torch threads "
             "per process an oversubscribed CPU slows training and evaluation several-fold: consider --threads 1")


class _StudyLog(dict):
    """``study.json``: the settings, the variants and one record per invocation (command, machine, seconds),
    rewritten whenever something finishes, so a killed study keeps what it knew."""

    def __init__(self, path: Path, settings: StudySettings, variants: list[Variant], command: str | None,
                 start: float) -> None:
        super().__init__(json.loads(path.read_text()) if path.exists() else {"invocations": []})
        self.path, self.start = path, start
        settings_now = _settings_dict(settings, ignore_budget=True)
        if self.get("settings") and self["settings"] != settings_now:
            log("warning: this folder was started with other settings; finished variants keep theirs")
        self.invocation = {"command": command or " ".join(sys.argv), "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
                           "machine": machine_info(), "seconds": None}
        self.update(settings=settings_now, preset=settings.preset, quick=settings.quick,
                    variants=[v.name for v in variants])
        self["invocations"].append(self.invocation)
        write_json(path, self)

    def save(self) -> None:
        self.invocation["seconds"] = time.monotonic() - self.start
        write_json(self.path, self)


def _prepare(settings: StudySettings, out: Path, meta: _StudyLog) -> dict[str, list]:
    """The expert data (collected or continued), the fixed test windows, and the shared perception."""
    base = settings.base_config()
    log("collecting expert data (train seeds from {0}, test seeds from {1})".format(
        settings.seed, settings.seed + TEST_SEED_OFFSET))
    data_start = time.monotonic()
    meta["data"] = prepare_data(settings, out / "data", base)
    meta["data_seconds"] = meta.get("data_seconds") or time.monotonic() - data_start
    batches = fixed_test_windows(out / "data", base, settings)
    meta["test_windows"] = {s: sum(b.shape[0] for b in bs) for s, bs in batches.items()}
    meta.save()
    if base.train.pretrain_steps and not (out / "perception").exists():
        log(f"pre-training the perception once for every variant ({base.train.pretrain_steps} steps)")
    shared_perception(settings, data_root=out / "data", out=out)
    return batches


def _train_variants(settings: StudySettings, out: Path, variants: list[Variant], batches: dict[str, list],
                    deadline: float | None, *, meta: _StudyLog, notes: list[str], report: Path) -> bool:
    """Train and evaluate every variant not done yet, ``settings.jobs`` at a time, the report rewritten after
    each; whether any was cut, failed or left out by the time budget (the study is then partial)."""
    from pfp_rl.study.outputs import m_perception_of

    todo = []
    for i, variant in enumerate(variants, 1):
        if (out / "runs" / variant.name / "done.json").exists():
            log(f"[{i}/{len(variants)}] {variant.name}: done, skipped")
        else:
            todo.append(variant)
    partial = False
    finished_times: list[float] = []

    def finished(name: str, status: str, record: dict | None) -> None:
        nonlocal partial
        if status != "done":
            partial = True
            notes.append({"budget": f"The time budget of {settings.time_budget_s} s ran out before {name} started.",
                          "cut": f"{name} was cut by the time budget; rerun the same command to resume it."}
                         .get(status, f"{name} failed: {status}"))
            log(notes[-1])
            return
        seconds = record["seconds"]["train"] + record["seconds"]["eval"]  # not the wait in a worker queue
        finished_times.append(seconds)
        remaining = sum(1 for v in variants if not (out / "runs" / v.name / "done.json").exists())
        eta = sum(finished_times) / len(finished_times) * remaining / settings.jobs
        m = m_perception_of(record)
        log(f"{name}: done in {seconds:.0f} s (train {record['seconds']['train']:.0f} s, eval "
             f"{record['seconds']['eval']:.0f} s); M_perception {'-' if m is None else f'{m:+.1f}%'}; "
             f"{remaining} to go, ~{eta / 60:.0f} min")
        meta.save()
        _write_report(out, report, partial=True, notes=notes)

    if settings.jobs == 1:
        for variant in todo:
            log(f"{variant.name}: training {settings.steps} steps, then evaluating")
            name, status, record = _variant_job(variant.name, settings, str(out), deadline, batches)
            finished(name, status, record)
            if status in ("budget", "cut"):
                break
        return partial
    import concurrent.futures
    import multiprocessing

    log(f"{len(todo)} variants to train, {settings.jobs} at a time ({settings.threads or 1} torch thread(s) each)")
    pool = concurrent.futures.ProcessPoolExecutor(settings.jobs, mp_context=multiprocessing.get_context("spawn"))
    with pool:
        futures = [pool.submit(_variant_job, variant.name, settings, str(out), deadline, None) for variant in todo]
        for future in concurrent.futures.as_completed(futures):
            finished(*future.result())
    return partial


def _after_the_tables(settings: StudySettings, out: Path, report: Path, done: dict, batches: dict[str, list], *,
                      meta: _StudyLog, notes: list[str]) -> None:
    """Once every variant is done: closed-loop driving, the figures, and (``ship_default``) the shipped
    checkpoints. A failure of driving or figures is a note in the report, not a lost study."""
    from pfp_rl.study.outputs import make_figures, run_driving, ship_checkpoints

    try:
        run_driving(settings, out, done)
    except Exception as err:  # noqa: BLE001 - keep the tables even if driving breaks
        notes.append(f"Closed-loop driving failed: {type(err).__name__}: {err}")
        log(notes[-1])
    try:
        meta["figures"] = make_figures(report.parent, done, batches)
    except Exception as err:  # noqa: BLE001
        notes.append(f"Figures failed: {type(err).__name__}: {err}")
        log(notes[-1])
    if settings.ship_default:
        meta["shipped"] = ship_checkpoints(done)


def _settings_dict(settings: StudySettings, *, ignore_budget: bool) -> dict[str, Any]:
    d = dataclasses.asdict(settings)
    if ignore_budget:
        d.pop("time_budget_s")
    d["variants"] = list(d["variants"]) if d["variants"] is not None else None
    return d
