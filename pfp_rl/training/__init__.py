"""Training: the loop (:mod:`~pfp_rl.training.loop`, with resume, time budget and DDP), perception
pre-training (:mod:`~pfp_rl.training.pretrain`), the ego's control forecast fitted on a trained world model
(:mod:`~pfp_rl.training.forecast_fit`; one fit from checkpoint to checkpoint: :mod:`~pfp_rl.training.forecast_run`),
torchrun helpers (:mod:`~pfp_rl.training.distributed`),
checkpoints (:mod:`~pfp_rl.training.checkpoint`) and opt-in ``torch.compile``
(:mod:`~pfp_rl.training.compile`).

The names below are imported on first use, so a module that needs only checkpoints does not load the
training loop and its data pipeline.

Examples:
    >>> from pfp_rl.training import load_model, train   # doctest: +SKIP
"""
from __future__ import annotations

from pfp_rl.lazy import lazy_exports

_EXPORTS: dict[str, str] = {
    "train": "pfp_rl.training.loop",
    "TrainResult": "pfp_rl.training.loop",
    "TrainingDiverged": "pfp_rl.training.loop",
    "pretrain_perception": "pfp_rl.training.pretrain",
    "with_forecast": "pfp_rl.training.forecast_fit",
    "encode_windows": "pfp_rl.training.forecast_fit",
    "fit_ego_forecast": "pfp_rl.training.forecast_fit",
    "fit_forecast_run": "pfp_rl.training.forecast_run",
    "ForecastFitSettings": "pfp_rl.training.forecast_run",
    "CheckpointError": "pfp_rl.training.checkpoint",
    "save_checkpoint": "pfp_rl.training.checkpoint",
    "load_checkpoint": "pfp_rl.training.checkpoint",
    "load_model": "pfp_rl.training.checkpoint",
    "compile_model": "pfp_rl.training.compile",
}

__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
