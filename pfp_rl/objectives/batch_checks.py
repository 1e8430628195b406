"""What both losses check of a batch and of a model's outputs, with errors that say what to change.

Every message names the entry (and its ``tensor_keys`` name for ``set_keys``), the shape received and
the one expected.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.objectives import LossModule

from pfp_rl.objectives.terms import control_loss


def require(condition: bool, message: str) -> None:
    """Raise ``ValueError(message)`` unless ``condition``."""
    if not condition:
        raise ValueError(message)


def entry(td: TensorDictBase, key: NestedKey, name: str, *, written_by: str = "the input batch") -> Tensor:
    """``td[key]``, or a ValueError saying which ``set_keys`` name to remap."""
    if key not in td.keys(include_nested=True):
        present = sorted(str(k) for k in td.keys(include_nested=True, leaves_only=True))
        raise ValueError(
            f"{written_by} has no entry {key!r} (tensor_keys.{name}); found {present}. Add it, or point "
            f"the loss to the right entry with loss.set_keys({name}=...)."
        )
    return td.get(key)


def time_window(
    td: TensorDictBase, key: NestedKey, name: str, *, start: int, length: int, step_ndim: int
) -> Tensor:
    """Frames ``start .. start + length - 1`` of a time-stacked entry ``[*batch, S, *step]``."""
    value = entry(td, key, name)
    time_dim = td.batch_dims
    require(
        value.ndim == time_dim + 1 + step_ndim,
        f"{key!r} has shape {tuple(value.shape)} in a TensorDict of batch_size {tuple(td.batch_size)}; "
        f"expected [*batch, S, <{step_ndim} per-frame dims>] with time as the first feature dim. If time is "
        f"a batch dim (batch_size [B, S]), set td.batch_size = td.batch_size[:-1] first.",
    )
    frames = value.shape[time_dim]
    require(
        frames >= start + length,
        f"{key!r} holds {frames} frames; this loss needs at least {start + length} (frames {start} to "
        f"{start + length - 1}). Sample sequences of config.data.sequence_length frames.",
    )
    if value.is_floating_point():
        bad = int((~torch.isfinite(value)).sum())
        require(
            bad == 0,
            f"{key!r} holds {bad} NaN or infinite values out of {value.numel()}; expected finite values. "
            f"Write a finite placeholder (e.g. 0) where a label is unknown and mark it False in its *_valid mask.",
        )
    return value.narrow(time_dim, start, length)


SAME_CONFIG = "Build the loss with the model's config (PFPLoss.from_config)."


def check_output(value: Tensor, key: NestedKey, expected: tuple[int, ...], *, hint: str = SAME_CONFIG) -> None:
    """Refuse a model output whose shape is not ``expected``, naming the key and how to fix it."""
    require(
        tuple(value.shape) == expected,
        f"The model wrote {key!r} of shape {tuple(value.shape)}; expected {expected} from the batch and the "
        f"loss's settings. {hint}",
    )


def control_term(
    loss: LossModule, td: TensorDictBase, *, speed: Tensor, steering: Tensor, gamma: float,
    speed_scale: float, steering_scale: float,
) -> Tensor:
    """Mean over the batch of :func:`control_loss` on the actor's outputs already written in ``td``."""
    tk, batch = loss.tensor_keys, tuple(td.batch_size)
    outputs = []
    for name in ("control_speed", "control_acceleration", "control_steering", "control_steering_rate"):
        key = getattr(tk, name)
        value = entry(td, key, name, written_by="The actor's output")
        check_output(value, key, (*batch, 1), hint="Control outputs hold one value per sample: [*batch, 1].")
        outputs.append(value)
    return control_loss(*outputs, speed, steering, gamma, speed_scale=speed_scale,
                        steering_scale=steering_scale).mean()


def check_weights(*, fractions: dict[str, float], weights: dict[str, float]) -> None:
    """Discounts must lie in (0, 1], weights must be >= 0."""
    for name, value in fractions.items():
        require(0 < value <= 1, f"{name} must be in (0, 1], got {value}.")
    for name, value in weights.items():
        require(value >= 0, f"{name} must be >= 0, got {value}.")


def check_scales(**scales: float) -> None:
    """Units of the control errors must be > 0."""
    for name, value in scales.items():
        require(value > 0, f"{name} must be > 0 (the unit of the control errors), got {value}.")


__all__ = ["SAME_CONFIG", "check_output", "check_scales", "check_weights", "control_term", "entry", "require", "time_window"]
