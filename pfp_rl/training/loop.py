"""Training: optional perception pre-training, then the full model with :class:`~pfp_rl.objectives.PFPLoss`.

:func:`train` is what ``pfp-rl train`` runs. One run lives in one folder::

    RUN/config.json              the PFPConfig
    RUN/checkpoints/latest.pt    model, optimiser, step, config, RNG states (pfp_rl.training.checkpoint)
    RUN/logs/scalars/*.csv       torchrl CSVLogger (train/*, eval/*); RUN/tensorboard/ when installed
    RUN/train_summary.json       final step, losses, evaluation, why it stopped, per-rank weight digests

Every step draws fresh sequences from the (balanced) sampler, runs the loss, clips the gradient
norm and takes an Adam step. The RNGs are reseeded from ``(seed, rank, step)`` at every step, so a
run resumed from a checkpoint (``resume=True``) takes exactly the steps an uninterrupted run takes.
A NaN or infinite loss or gradient stops training with :class:`TrainingDiverged` before anything is
written: the last checkpoint stays the last good one. Under ``torchrun`` each rank reads its own
replay-buffer sampler, gradients are averaged by ``DistributedDataParallel`` and rank 0 logs and
writes checkpoints.
"""
from __future__ import annotations

import importlib.util
import json
import random
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Literal

import numpy as np
import torch
from tensordict import TensorDictBase
from tqdm.auto import tqdm

from pfp_rl import keys
from pfp_rl.config.pfp_config import PFPConfig
from pfp_rl.models.pfp_model import PFPModel, build_model
from pfp_rl.objectives.pfp_loss import PFPLoss
from pfp_rl.training.calibrate import calibrate_odometry
from pfp_rl.training.checkpoint import (
    PERCEPTION_CHECKPOINT,
    CheckpointError,
    FINE_TUNING_MAY_CHANGE,
    check_same_config,
    checkpoint_config,
    load_checkpoint,
    load_perception,
    load_state,
    save_checkpoint,
    save_perception,
    set_rng_state,
)
from pfp_rl.training.compile import compile_model
from pfp_rl.training.distributed import (
    DistInfo,
    any_rank,
    barrier,
    broadcast_buffers,
    close_distributed,
    gather_digests,
    init_distributed,
)
from pfp_rl.training.lr_schedule import cosine_lr, set_lr
from pfp_rl.training.pretrain import pretrain_perception

__all__ = ["train", "TrainResult", "TrainingDiverged", "LOSS_NAMES", "sample_diversity"]

LOSS_NAMES = ("loss_segmentation", "loss_depth", "loss_flow", "loss_kl", "loss_control")
OPTIONAL_LOSS_NAMES = ("loss_ego_controls",)
"""Terms only some models have (the ego-control forecast of ``decoder.odometry_controls="predicted"``)."""


def loss_names(terms: TensorDictBase) -> tuple[str, ...]:
    """The terms of a :class:`PFPLoss` output that sum to the training loss."""
    return LOSS_NAMES + tuple(name for name in OPTIONAL_LOSS_NAMES if name in terms.keys())


Sampler = Callable[[], TensorDictBase]
"""Returns one training batch ``[B]`` with entries ``[B, S, ...]`` (``pfp_rl.data.dataset``'s sequence sampler)."""


class TrainingDiverged(FloatingPointError):
    """The loss or the gradient became NaN or infinite; nothing was written after the last good step."""


@dataclass
class TrainResult:
    """What :func:`train` returns (and writes to ``RUN/train_summary.json``)."""

    step: int
    checkpoint: str
    stopped: Literal["steps", "time_budget"]
    losses: dict[str, float] = field(default_factory=dict)
    eval: dict[str, float] = field(default_factory=dict)
    seconds: float = 0.0
    rank_digests: list[str] = field(default_factory=list)


def step_seed(seed: int, rank: int, step: int, *, phase: int = 0) -> int:
    """A well-mixed 63-bit seed for one step of one rank (phase 0: training, 1: pre-training, 2: calibration)."""
    entropy = [seed, rank, phase, step]
    return int(np.random.SeedSequence(entropy).generate_state(2, np.uint64)[0] >> np.uint64(1))


def _reseed(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


class _SigmaProbe:
    """Keeps the last mean sigma the present (and future) distribution produced, via forward hooks."""

    def __init__(self, model: PFPModel) -> None:
        self.values: dict[str, float] = {}
        for name in ("present", "future"):
            if name in model.parts:
                model.parts[name].register_forward_hook(self._hook(name))

    def _hook(self, name: str):
        def hook(module, inputs, output) -> None:
            self.values[f"{name}_sigma"] = float(output[1].detach().mean())
        return hook


@torch.no_grad()
def sample_diversity(model: PFPModel, batch: TensorDictBase, *, samples: int = 4) -> dict[str, float]:
    """How different K futures from the present distribution are: a latent-collapse alarm.

    Returns ``sample_diversity``, the mean over pairs of samples of the fraction of future pixels
    whose predicted class differs (0 = every sample gives the same future), the present
    distribution's mean ``present_sigma`` and its mean differential entropy ``present_entropy``.
    All K samples run in one batched call on the batch expanded along a new leading dim.
    """
    from pfp_rl.evaluation.metrics import differential_entropy

    present = model.with_latent_source("present")
    out = present(batch.expand(samples, *batch.batch_size).clone(False))
    labels = out.get(keys.PRED_SEGMENTATION).argmax(-3)  # [K, B, N_f, H, W]
    pairs = [(a, b) for a in range(samples) for b in range(a + 1, samples)]
    result = {"sample_diversity": float(torch.stack([(labels[a] != labels[b]).float().mean() for a, b in pairs]).mean())
              if pairs else 0.0}
    if keys.PRESENT_SCALE in out.keys(include_nested=True):
        scale = out.get(keys.PRESENT_SCALE)[0]
        result["present_sigma"] = float(scale.mean())
        result["present_entropy"] = float(differential_entropy(scale).mean())
    return result


@torch.no_grad()
def evaluate_losses(loss_fn: PFPLoss, model: PFPModel, batches: list[TensorDictBase], device: torch.device,
                    *, samples: int = 4) -> dict[str, float]:
    """Held-out losses (model in eval mode) plus :func:`sample_diversity`, averaged over ``batches``."""
    was_training = model.training
    model.eval()
    totals: dict[str, float] = {}
    for batch in batches:
        batch = batch.to(device)
        losses = loss_fn(batch)
        values = {name: float(losses[name]) for name in loss_names(losses)}
        values["loss"] = sum(values.values())
        values.update(sample_diversity(model, batch, samples=samples))
        for name, value in values.items():
            totals[name] = totals.get(name, 0.0) + value / len(batches)
    model.train(was_training)
    return totals


class _Loggers:
    """torchrl loggers on rank 0: CSV always, TensorBoard when the package is importable."""

    def __init__(self, out: Path, *, enabled: bool, tensorboard: bool | None) -> None:
        self.loggers = []
        if not enabled:
            return
        from torchrl.record.loggers import CSVLogger

        self.loggers.append(CSVLogger(exp_name="logs", log_dir=str(out)))
        if tensorboard is None:
            tensorboard = importlib.util.find_spec("tensorboard") is not None
        if tensorboard:
            from torchrl.record.loggers import TensorboardLogger

            self.loggers.append(TensorboardLogger(exp_name="tensorboard", log_dir=str(out)))

    def log(self, prefix: str, values: dict[str, float], step: int) -> None:
        for logger in self.loggers:
            for name, value in values.items():
                logger.log_scalar(f"{prefix}/{name}", value, step=step)


def train(
    config: PFPConfig,
    *,
    sample: Sampler | None = None,
    eval_batches: list[TensorDictBase] | None = None,
    data: str | Path | None = None,
    eval_data: str | Path | None = None,
    out: str | Path,
    device: str | torch.device | None = None,
    resume: bool = False,
    time_budget_s: float | None = None,
    progress: bool = True,
    tensorboard: bool | None = None,
    eval_sequences: int = 16,
    compile: bool = False,
    perception_from: str | Path | None = None,
    init_from: str | Path | None = None,
) -> TrainResult:
    """Train ``config``'s model and write checkpoints, logs and a summary under ``out``.

    Args:
        config: model, loss and training settings (``config.train``: lr, batch size, steps,
            grad clip, pre-training steps, eval / checkpoint / log intervals, seed).
        sample: a batch source (returns ``[B]`` batches of ``S = T + N_f`` frames). Give this, or
            ``data``: one or more dataset folders written by ``pfp-rl collect``, each rank reading
            them with its own balanced :class:`~pfp_rl.data.sampling.SequenceSampler`).
        eval_batches: held-out batches for the periodic evaluation; or ``eval_data`` (a buffer
            folder); with neither, batches held out from ``data`` (or drawn once from ``sample``).
        out: the run folder.
        device: default cuda if available, else cpu. Under torchrun each rank takes its own GPU.
        resume: continue from ``out/checkpoints/latest.pt`` (same model config required).
        time_budget_s: stop (with a checkpoint) once training has run this long.
        progress: show a progress bar with the current losses (rank 0).
        tensorboard: also log to TensorBoard; default: when it is installed.
        eval_sequences: held-out sequences of the periodic evaluation.
        compile: ``torch.compile`` the networks (:func:`pfp_rl.training.compile.compile_model`) before the
            main training loop. Opt-in: on 1 CPU core it gave ~1.1x per step after minutes of
            compilation (docs/PERFORMANCE.md).
        perception_from: a checkpoint with a pre-trained perception (:func:`pfp_rl.training.checkpoint.
            load_perception`, e.g. another run's ``checkpoints/perception.pt``) to start from, frozen,
            instead of pre-training one: every variant of a study shares one perception.
        init_from: a checkpoint of the same model config to fine-tune (e.g. the shipped ``cpu.pt``): every weight
            starts as its, its perception stays frozen, no pre-training runs, and with ``decoder.odometry`` the
            odometry map is re-fitted to this run's data before the first step, as in any fresh run. A
            resumed run continues from its own checkpoint instead.

    Raises:
        TrainingDiverged: the loss or gradient became NaN/inf; the last good checkpoint is kept.
        CheckpointError: ``resume`` with a missing, truncated or incompatible checkpoint.
        ValueError: data that does not fit the config (resolution, classes, too short episodes).
    """
    if init_from is not None and perception_from is not None:
        raise ValueError("init_from already brings a frozen perception: pass init_from or perception_from, not both.")
    info = init_distributed(device)
    try:
        return _train(config, info, sample=sample, eval_batches=eval_batches, data=data, eval_data=eval_data,
                      out=Path(out), resume=resume, time_budget_s=time_budget_s, progress=progress,
                      tensorboard=tensorboard, eval_sequences=eval_sequences, compile=compile,
                      perception_from=perception_from, init_from=init_from)
    finally:
        close_distributed(info)


def _open_data(config: PFPConfig, info: DistInfo, data, eval_data, sample, eval_batches, eval_sequences: int):
    """The training batch source and the fixed evaluation batches."""
    from pfp_rl.data.sampling import SequenceSampler
    from pfp_rl.data.sources import fixed_batches, open_datasets

    d, tc = config.data, config.train
    if sample is None:
        if data is None:
            raise ValueError("train() needs data: pass data=PATH (one or more `pfp-rl collect` folders) or sample=...")
        datasets = open_datasets(data, config)  # each rank opens its own reader on the memmap storage
        sample = SequenceSampler(datasets, sequence_length=d.sequence_length, batch_size=tc.batch_size,
                                 present_index=d.present_index, balanced=True)
        if eval_batches is None and eval_data is None:
            if info.is_main:
                print("pfp_rl.train: no --eval-data given; evaluating on fixed batches of the training data.")
            eval_batches = fixed_batches(datasets, config, sequences=eval_sequences, batch_size=tc.batch_size)
    if eval_batches is None and eval_data is not None:
        eval_batches = fixed_batches(eval_data, config, sequences=eval_sequences, batch_size=tc.batch_size)
    if eval_batches is None:
        state = torch.get_rng_state()
        torch.manual_seed(tc.seed + 10_000)
        eval_batches = [sample()]
        torch.set_rng_state(state)
    return sample, eval_batches


def _resumed_payload(ckpt_path: Path, info: DistInfo, *, resume: bool) -> dict | None:
    """The checkpoint a resumed run continues from; None for a fresh run, which must not overwrite one."""
    if resume:
        return load_checkpoint(ckpt_path, map_location=info.device)
    if ckpt_path.exists():
        raise CheckpointError(f"{str(ckpt_path.parents[1])!r} already holds a run ({ckpt_path}); pass --resume to "
                              f"continue it or choose another --out folder.")
    return None


def _with_recorded_scale(config: PFPConfig, data, payload: dict | None, *, source: str) -> PFPConfig:
    """``config`` with its training data's camera scale recorded (``data.metres_per_pixel``,
    :func:`~pfp_rl.data.sources.with_camera_scale`); a resumed run keeps the one its checkpoint recorded."""
    from pfp_rl.data.sources import with_camera_scale

    if payload is not None and config.data.metres_per_pixel is None:
        stored = checkpoint_config(payload, source=source)
        return config.replace(data={"metres_per_pixel": stored.data.metres_per_pixel})
    return with_camera_scale(config, data)


def _model_to_train(config: PFPConfig, info: DistInfo, payload: dict | None, *, source: str,
                    init_from: str | Path | None = None) -> PFPModel:
    """The model, with the checkpoint's weights when resuming from ``payload``, else with those of the
    checkpoint at ``init_from`` (if any), its perception frozen."""
    if info.distributed:
        torch.set_num_threads(max(1, torch.get_num_threads() // info.world_size))
    torch.manual_seed(config.train.seed)  # identical initial weights on every rank
    model = build_model(config, latent_source="present").to(info.device)
    if payload is not None:
        frozen = bool(payload["extra"].get("perception_frozen"))
    elif init_from is not None:  # a fine-tuned model keeps the perception it brings
        payload, source, frozen = load_checkpoint(init_from, map_location=info.device), str(init_from), True
    else:
        return model
    check_same_config(checkpoint_config(payload, source=source), config, source=source,
                      ignore=FINE_TUNING_MAY_CHANGE if init_from is not None else ("train", "name"))
    load_state(model, payload["model"], source=source)
    if frozen:
        model.freeze_perception()
    return model


def _frozen_perception(model: PFPModel, config: PFPConfig, info: DistInfo, payload: dict | None, *, sample,
                       eval_batches, loggers: _Loggers, perception_from, init_from, progress: bool,
                       ckpt_path: Path) -> bool:
    """Whether the perception is frozen: a resumed run's as it was, a fine-tuned model's (``init_from``), one
    loaded from ``perception_from``, or one pre-trained here (``config.train.pretrain_steps`` > 0) and saved
    beside the checkpoints."""
    tc = config.train
    if payload is not None:
        return bool(payload["extra"].get("perception_frozen"))
    if init_from is not None:  # frozen by _model_to_train with the weights it brought
        return True
    if perception_from is not None:
        load_perception(model, perception_from)
        return True
    if tc.pretrain_steps == 0:
        return False
    bar = tqdm(total=tc.pretrain_steps, desc="pretrain perception", disable=not (progress and info.is_main))

    def on_step(step: int, losses: dict[str, float]) -> None:
        bar.update(1)
        bar.set_postfix({k.removeprefix("pretrain_"): f"{v:.3f}" for k, v in losses.items()})
        if step % tc.log_every == 0 or "pretrain_miou" in losses:
            loggers.log("pretrain", losses, step)

    _reseed(step_seed(tc.seed, info.rank, 0, phase=1))
    # Every rank pre-trains on its own batches; rank 0's weights are then broadcast.
    kept = pretrain_perception(model, sample, steps=tc.pretrain_steps, lr=tc.pretrain_lr or tc.lr,
                               grad_clip=tc.grad_clip, device=info.device, callback=on_step,
                               eval_batches=eval_batches if info.is_main else None, eval_every=tc.eval_every,
                               keep_best=tc.pretrain_keep_best)
    if "pretrain_kept_step" in kept:
        loggers.log("pretrain", {k: kept[k] for k in ("pretrain_kept_step", "pretrain_kept_miou")}, tc.pretrain_steps)
    bar.close()
    if info.distributed:
        import torch.distributed as dist

        for part in model.pretrained_parts().values():
            for tensor in part.state_dict().values():
                dist.broadcast(tensor, src=0)
    if info.is_main:
        save_perception(ckpt_path.with_name(PERCEPTION_CHECKPOINT), model, pretrain_steps=tc.pretrain_steps)
    return True


def _calibrate(model: PFPModel, info: DistInfo, sample, loggers: _Loggers, *, seed: int) -> None:
    """Fit the odometry's map on rank 0's batches (:func:`~pfp_rl.training.calibrate.calibrate_odometry`), then
    broadcast it: a fresh run's only step before training with ``decoder.odometry``."""
    _reseed(step_seed(seed, 0, 0, phase=2))
    error = calibrate_odometry(model.parts["odometry"], sample,
                               controls_index=model.io.data.present_index - model.config.decoder.odometry_lag)
    if info.distributed:
        import torch.distributed as dist

        dist.broadcast(model.parts["odometry"].motion.weight.data, src=0)
    loggers.log("calibrate", {"odometry_epe": error}, 0)


def _optimizer(model: PFPModel, payload: dict | None, *, lr: float, ckpt_path: Path
               ) -> tuple[list[torch.nn.Parameter], torch.optim.Optimizer, int]:
    """Adam on the trainable parameters, and the step to start from (a resumed run's state and RNG restored)."""
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(params, lr=lr)
    if payload is None:
        return params, optimizer, 0
    if payload["optimizer"] is None:
        raise CheckpointError(f"{ckpt_path} holds no optimiser state, so training cannot resume from it.")
    optimizer.load_state_dict(payload["optimizer"])
    if payload["rng"] is not None:
        set_rng_state(payload["rng"])
    return params, optimizer, int(payload["step"])


def _optimise(train_loss, batch: TensorDictBase, optimizer: torch.optim.Optimizer, params: list, *, grad_clip: float,
              info: DistInfo, step: int, ckpt_path: Path) -> dict[str, float]:
    """One clipped Adam step on ``batch``; its losses and gradient norm. A non-finite loss or gradient on any
    rank stops the run (:class:`TrainingDiverged`), the last good checkpoint kept."""
    terms = train_loss(batch)
    names = loss_names(terms)
    total = sum(terms[name] for name in names)
    if any_rank(not bool(torch.isfinite(total)), info):
        _diverged(f"The training loss became non-finite at step {step + 1}: "
                  + ", ".join(f"{n}={terms[n].item():.4g}" for n in names), ckpt_path)
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(params, grad_clip)
    if any_rank(not bool(torch.isfinite(grad_norm)), info):
        _diverged(f"The gradient norm became {float(grad_norm)} at step {step + 1} (loss {float(total):.4g})",
                  ckpt_path)
    optimizer.step()
    return {**{name: terms[name].item() for name in names}, "loss": total.item(), "grad_norm": float(grad_norm)}


def _train(config: PFPConfig, info: DistInfo, *, sample, eval_batches, data, eval_data, out: Path, resume: bool,
           time_budget_s: float | None, progress: bool, tensorboard: bool | None,
           eval_sequences: int, compile: bool, perception_from, init_from) -> TrainResult:
    ckpt_path = out / "checkpoints" / "latest.pt"
    payload = _resumed_payload(ckpt_path, info, resume=resume)
    if sample is None and data is not None:
        config = _with_recorded_scale(config, data, payload, source=str(ckpt_path))
    tc, device, main = config.train, info.device, info.is_main
    model = _model_to_train(config, info, payload, source=str(ckpt_path), init_from=init_from)
    sample, eval_batches = _open_data(config, info, data, eval_data, sample, eval_batches, eval_sequences)
    if main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.json").write_text(json.dumps(config.to_dict(), indent=2))
        if payload is not None:
            _trim_logs(out, int(payload["step"]))
    loggers = _Loggers(out, enabled=main, tensorboard=tensorboard)
    start = time.monotonic()
    frozen = _frozen_perception(model, config, info, payload, sample=sample, eval_batches=eval_batches,
                                loggers=loggers, perception_from=perception_from, init_from=init_from, progress=progress,
                                ckpt_path=ckpt_path)
    if payload is None and config.decoder.odometry:
        _calibrate(model, info, sample, loggers, seed=tc.seed)
    if compile:
        compile_model(model)
    loss_fn = PFPLoss.from_config(model, config).to(device)
    params, optimizer, step = _optimizer(model, payload, lr=tc.lr, ckpt_path=ckpt_path)
    train_loss = loss_fn
    if info.distributed:
        from torch.nn.parallel import DistributedDataParallel

        train_loss = DistributedDataParallel(loss_fn, device_ids=None)
    probe = _SigmaProbe(model)
    extra = {"perception_frozen": frozen, "world_size": info.world_size}

    def checkpoint() -> None:
        broadcast_buffers(model, info)
        if main:
            save_checkpoint(ckpt_path, model=model, optimizer=optimizer, step=step, config=config, extra=extra)
        barrier(info)

    bar = tqdm(total=tc.steps, initial=step, desc="train", disable=not (progress and main), dynamic_ncols=True)
    model.train()
    losses: dict[str, float] = {}
    evaluation: dict[str, float] = {}
    stopped: Literal["steps", "time_budget"] = "steps"
    while step < tc.steps:
        if time_budget_s is not None and any_rank(time.monotonic() - start > time_budget_s, info):
            stopped = "time_budget"
            break
        _reseed(step_seed(tc.seed, info.rank, step))
        set_lr(optimizer, cosine_lr(step, steps=tc.steps, lr=tc.lr, lr_final=tc.lr_final))
        losses = _optimise(train_loss, sample().to(device), optimizer, params, grad_clip=tc.grad_clip, info=info,
                           step=step, ckpt_path=ckpt_path)
        step += 1
        losses.update(probe.values)
        bar.update(1)
        bar.set_postfix(_postfix(losses))
        if step % tc.log_every == 0:
            loggers.log("train", losses, step)
        if step % tc.eval_every == 0 and main:
            evaluation = evaluate_losses(loss_fn, model, eval_batches, device)
            loggers.log("eval", evaluation, step)
        if step % tc.checkpoint_every == 0:
            checkpoint()
    bar.close()
    checkpoint()
    if main and (not evaluation or step % tc.eval_every):
        evaluation = evaluate_losses(loss_fn, model, eval_batches, device)
        loggers.log("eval", evaluation, step)
    return _summary(model, info, out, step=step, stopped=stopped, losses=losses, evaluation=evaluation,
                    seconds=time.monotonic() - start)


def _postfix(losses: dict[str, float]) -> dict[str, str]:
    """What the progress bar shows of a step's losses."""
    shown = {"loss": f"{losses['loss']:.3f}", "seg": f"{losses['loss_segmentation']:.3f}",
             "depth": f"{losses['loss_depth']:.3f}", "kl": f"{losses['loss_kl']:.4f}"}
    if "present_sigma" in losses:
        shown["sigma"] = f"{losses['present_sigma']:.3f}"
    return shown


def _summary(model: PFPModel, info: DistInfo, out: Path, *, step: int, stopped: str, losses: dict[str, float],
             evaluation: dict[str, float], seconds: float) -> TrainResult:
    """The run's result, written to ``out/train_summary.json``; warns if the ranks' weights differ."""
    digests = gather_digests(model, info)
    if info.is_main and len(set(digests)) > 1:
        print(f"pfp_rl.train: warning: the ranks ended with different weights: {digests}")
    result = TrainResult(step=step, checkpoint=str(out / "checkpoints" / "latest.pt"), stopped=stopped, losses=losses,
                         eval=evaluation, seconds=seconds, rank_digests=digests)
    if info.is_main:
        (out / "train_summary.json").write_text(json.dumps(asdict(result), indent=2))
    return result


def _trim_logs(out: Path, step: int) -> None:
    """Drop the CSV log rows after ``step`` (the checkpoint resumed from): a run killed after its last
    checkpoint had logged steps that the resumed run logs again. Pre-training logs are kept (it is not redone)."""
    for csv in (out / "logs" / "scalars").rglob("*.csv"):
        if csv.parent.name == "pretrain":
            continue
        lines = csv.read_text().splitlines()
        kept = [line for line in lines if line and float(line.split(",", 1)[0]) <= step]
        if len(kept) != len(lines):
            csv.write_text("".join(f"{line}\n" for line in kept))


def _diverged(message: str, ckpt_path: Path) -> None:
    kept = "no checkpoint was written yet"
    if ckpt_path.exists():
        try:
            load_checkpoint(ckpt_path)  # verifies its checksum and that its weights are finite
            kept = f"the last good checkpoint is {ckpt_path}"
        except CheckpointError as error:
            kept = f"the last checkpoint, {ckpt_path}, is not good either ({error})"
    raise TrainingDiverged(f"{message}. Training stopped and wrote nothing more; {kept}. Lower train.lr or "
                           f"train.grad_clip, or check the data for extreme labels.")
