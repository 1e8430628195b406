"""Opt-in ``torch.compile`` of a model's networks, in place.

The TensorDict plumbing and the future predictor's recurrence stay eager Python; what is compiled
are the convolutional networks inside: perception, dynamics, the two distributions, the decoders,
the control head, and each layer (ConvGRU cell, residual convolutions) of the future predictor.
``nn.Module.compile`` keeps the parameters and their names, so checkpoints, optimisers and
``load_state_dict`` work as before.

Measured on 1 CPU core (docs/PERFORMANCE.md, ``python benchmarks/train_step.py --compile``): about
1.1x per training step on the cpu preset after minutes of compilation, and no gain for imagined
rollouts, so it is off by default. On a GPU the fusions are worth more; measure there.

Examples:
    >>> from pfp_rl.config import PFPConfig
    >>> from pfp_rl.models import build_model
    >>> model = compile_model(build_model(PFPConfig.preset("debug")), parts=("decoders",))
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from torch import nn

from pfp_rl.models.pfp_model import PFPModel

COMPILABLE: tuple[str, ...] = ("perception", "dynamics", "present", "future", "predictor", "decoders", "control")
"""The parts :func:`compile_model` can compile (keys of ``PFPModel.parts``)."""


def _modules_of(name: str, part: nn.Module) -> list[nn.Module]:
    if name == "predictor":  # its step() loops over the layers in Python: compile each layer
        return [*part.grus, *part.spatial]
    return [part]


def compile_model(model: PFPModel, *, parts: Sequence[str] | None = None, **compile_kwargs: Any) -> PFPModel:
    """Compile ``parts`` of ``model`` in place with ``torch.compile(**compile_kwargs)``; returns ``model``.

    ``parts`` defaults to every part of :data:`COMPILABLE` the model has (a deterministic model has
    no distributions). Compilation happens at the first call of each part (minutes on a CPU for the
    cpu preset).

    Raises:
        ValueError: an unknown part name.
    """
    available = model.parts
    if parts is None:
        parts = [p for p in COMPILABLE if p in available]
    unknown = [p for p in parts if p not in available or p not in COMPILABLE]
    if unknown:
        raise ValueError(f"Cannot compile parts {unknown}; choose from {tuple(p for p in COMPILABLE if p in available)}.")
    for name in parts:
        for module in _modules_of(name, available[name]):
            module.compile(**compile_kwargs)
    return model


__all__ = ["COMPILABLE", "compile_model"]
