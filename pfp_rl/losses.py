"""The paper's training losses (section 3.6) as TorchRL ``LossModule``s.

:class:`PFPLoss` trains the whole network: future segmentation, depth and flow, the KL between
the future and present distributions, and the control head. :class:`ConditionalImitationLoss` is
the control term alone, for any actor on batches from an expert replay buffer. The per-term
tensor functions live in :mod:`pfp_rl.loss_terms`.

Both read a TensorDict of batch ``[*]`` (usually ``[B]``) whose entries hold ``S`` consecutive
frames in the first feature dim, e.g. ``"pixels"`` ``[*, S, 3, H, W]`` (see :mod:`pfp_rl.keys`),
and return a TensorDict of scalar ``loss_*`` entries whose sum is the total loss. The input is not
modified: the network runs on a shallow copy.

Examples:
    >>> from pfp_rl.config import PFPConfig
    >>> from pfp_rl.model import build_model
    >>> cfg = PFPConfig.preset("debug")
    >>> loss_fn = PFPLoss.from_config(build_model(cfg), cfg)
    >>> losses = loss_fn(batch)  # doctest: +SKIP
    >>> sum(losses.values()).backward()  # doctest: +SKIP
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.envs.utils import ExplorationType
from torchrl.objectives import LossModule

from pfp_rl import keys
from pfp_rl.loss_terms import (
    control_loss,
    diagonal_gaussian_kl,
    discounted_sum,
    huber_flow_loss,
    scale_invariant_depth_loss,
    top_k_cross_entropy,
)

if TYPE_CHECKING:
    from pfp_rl.config import PFPConfig

__all__ = ["PFPLoss", "ConditionalImitationLoss"]


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


def _get(td: TensorDictBase, key: NestedKey, name: str, *, written_by: str = "the input batch") -> Tensor:
    """``td[key]``, or a ValueError saying which ``set_keys`` name to remap."""
    if key not in td.keys(include_nested=True):
        present = sorted(str(k) for k in td.keys(include_nested=True, leaves_only=True))
        raise ValueError(
            f"{written_by} has no entry {key!r} (tensor_keys.{name}); found {present}. Add it, or point "
            f"the loss to the right entry with loss.set_keys({name}=...)."
        )
    return td.get(key)


def _frames(
    td: TensorDictBase, key: NestedKey, name: str, *, start: int, length: int, step_ndim: int
) -> Tensor:
    """Frames ``start .. start + length - 1`` of a time-stacked entry ``[*batch, S, *step]``."""
    value = _get(td, key, name)
    time_dim = td.batch_dims
    _require(
        value.ndim == time_dim + 1 + step_ndim,
        f"{key!r} has shape {tuple(value.shape)} in a TensorDict of batch_size {tuple(td.batch_size)}; "
        f"expected [*batch, S, <{step_ndim} per-frame dims>] with time as the first feature dim. If time is "
        f"a batch dim (batch_size [B, S]), set td.batch_size = td.batch_size[:-1] first.",
    )
    frames = value.shape[time_dim]
    _require(
        frames >= start + length,
        f"{key!r} holds {frames} frames; this loss needs at least {start + length} (frames {start} to "
        f"{start + length - 1}). Sample sequences of config.data.sequence_length frames.",
    )
    if value.is_floating_point():
        bad = int((~torch.isfinite(value)).sum())
        _require(
            bad == 0,
            f"{key!r} holds {bad} NaN or infinite values out of {value.numel()}; expected finite values. "
            f"Write a finite placeholder (e.g. 0) where a label is unknown and mark it False in its *_valid mask.",
        )
    return value.narrow(time_dim, start, length)


_SAME_CONFIG = "Build the loss with the model's config (PFPLoss.from_config)."


def _check_output(value: Tensor, key: NestedKey, expected: tuple[int, ...], *, hint: str = _SAME_CONFIG) -> None:
    _require(
        tuple(value.shape) == expected,
        f"The model wrote {key!r} of shape {tuple(value.shape)}; expected {expected} from the batch and the "
        f"loss's settings. {hint}",
    )


def _control_term(
    loss: LossModule, td: TensorDictBase, *, speed: Tensor, steering: Tensor, gamma: float,
    speed_scale: float, steering_scale: float,
) -> Tensor:
    """Mean over the batch of :func:`control_loss` on the actor's outputs already written in ``td``."""
    tk, batch = loss.tensor_keys, tuple(td.batch_size)
    outputs = []
    for name in ("control_speed", "control_acceleration", "control_steering", "control_steering_rate"):
        key = getattr(tk, name)
        value = _get(td, key, name, written_by="The actor's output")
        _check_output(value, key, (*batch, 1), hint="Control outputs hold one value per sample: [*batch, 1].")
        outputs.append(value)
    return control_loss(*outputs, speed, steering, gamma, speed_scale=speed_scale,
                        steering_scale=steering_scale).mean()


def _check_weights(*, fractions: dict[str, float], weights: dict[str, float]) -> None:
    for name, value in fractions.items():
        _require(0 < value <= 1, f"{name} must be in (0, 1], got {value}.")
    for name, value in weights.items():
        _require(value >= 0, f"{name} must be >= 0, got {value}.")


def _check_scales(**scales: float) -> None:
    for name, value in scales.items():
        _require(value > 0, f"{name} must be > 0 (the unit of the control errors), got {value}.")


class PFPLoss(LossModule):
    """Training loss of the probabilistic future prediction model (paper section 3.6).

    The model runs with its latent drawn from the *future* distribution
    (``model.with_latent_source("future")``, which shares the weights) and the loss is sampled:
    ``deterministic_sampling_mode`` is ``ExplorationType.RANDOM``. With ``T = past_frames``,
    ``N_f = future_frames`` and ``N_c = control_horizon``, prediction ``i = 1 .. N_f`` is compared
    with label frame ``T - 1 + i`` and the control outputs with the expert's speed and steering at
    frames ``T - 1 .. T - 2 + N_c``. Every term is averaged over the batch:

    - ``loss_segmentation`` = lambda_fp * lambda_s * sum_i gamma_f^(i-1) top-k CE(i)
    - ``loss_depth`` = lambda_fp * lambda_d * sum_i gamma_f^(i-1) scale-invariant depth loss(i)
    - ``loss_flow`` = lambda_fp * lambda_f * sum_i gamma_f^(i-1) Huber flow loss(i)
    - ``loss_kl`` = lambda_p * KL(F || P); 0 for a deterministic model (no distribution outputs)
    - ``loss_control`` = lambda_c * L_c (:func:`pfp_rl.loss_terms.control_loss`)

    Args:
        model: the network as a TensorDict module with a ``with_latent_source(source)`` method
            (``pfp_rl.model.build_model``).
        past_frames: T, context frames including the present one.
        future_frames: N_f, predicted frames.
        control_horizon: N_c, future steps of the control loss, in [1, N_f + 1].
        gamma_future, lambda_segmentation, lambda_depth, lambda_flow, lambda_future_prediction,
        lambda_probabilistic, gamma_control, lambda_control: the paper's gamma_f, lambda_s,
            lambda_d, lambda_f, lambda_fp, lambda_p, gamma_c, lambda_c (defaults are the paper's).
        top_k_ratio: fraction of hardest pixels kept by the top-k cross-entropy (not in the paper).
        flow_huber_delta: Huber threshold of the flow loss, in pixels (not in the paper).
        control_speed_scale, control_steering_scale: units of the control errors (m/s, rad); 1 is the
            paper's raw loss, the data's standard deviations normalise it (``config.control``).

    Shapes:
        input batch ``[*]``: ``"pixels"`` [*, S, 3, H, W], ``("labels", "segmentation")`` [*, S, H, W],
        ``("labels", "depth"|"depth_valid")`` [*, S, 1, H, W], ``("labels", "flow")`` [*, S, 2, H, W],
        ``("labels", "flow_valid")`` [*, S, 1, H, W], ``"speed"``, ``"steering"`` [*, S, 1],
        ``"command"`` [*, S], with S >= T + N_f -> TensorDict of five scalars, batch ``[]``.
    """

    @dataclass
    class _AcceptedKeys:
        """Entries read from the batch and from the model's output; remap with ``set_keys``.

        ``pixels`` and ``command`` are read by the model itself: the loss only checks them, so
        remapping them here means also changing the model's ``in_keys``. ``latent`` is dropped from
        the input, so that a latent left by an earlier model call is not reused instead of a sample.
        """

        pixels: NestedKey = keys.PIXELS
        command: NestedKey = keys.COMMAND
        segmentation: NestedKey = keys.SEGMENTATION
        depth: NestedKey = keys.DEPTH
        depth_valid: NestedKey = keys.DEPTH_VALID
        flow: NestedKey = keys.FLOW
        flow_valid: NestedKey = keys.FLOW_VALID
        speed: NestedKey = keys.SPEED
        steering: NestedKey = keys.STEERING
        pred_segmentation: NestedKey = keys.PRED_SEGMENTATION
        pred_depth: NestedKey = keys.PRED_DEPTH
        pred_flow: NestedKey = keys.PRED_FLOW
        control_speed: NestedKey = keys.CONTROL_SPEED
        control_acceleration: NestedKey = keys.CONTROL_ACCELERATION
        control_steering: NestedKey = keys.CONTROL_STEERING
        control_steering_rate: NestedKey = keys.CONTROL_STEERING_RATE
        present_loc: NestedKey = keys.PRESENT_LOC
        present_scale: NestedKey = keys.PRESENT_SCALE
        future_loc: NestedKey = keys.FUTURE_LOC
        future_scale: NestedKey = keys.FUTURE_SCALE
        latent: NestedKey = keys.LATENT

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    # LossModule.forward defaults to DETERMINISTIC, which would feed the future distribution's mean.
    deterministic_sampling_mode = ExplorationType.RANDOM

    def __init__(
        self,
        model: TensorDictModuleBase,
        *,
        past_frames: int,
        future_frames: int,
        control_horizon: int,
        gamma_future: float = 0.6,
        lambda_segmentation: float = 1.0,
        lambda_depth: float = 1.0,
        lambda_flow: float = 0.5,
        lambda_future_prediction: float = 1.0,
        lambda_probabilistic: float = 0.005,
        gamma_control: float = 0.7,
        lambda_control: float = 1.0,
        top_k_ratio: float = 0.25,
        flow_huber_delta: float = 1.0,
        control_speed_scale: float = 1.0,
        control_steering_scale: float = 1.0,
    ) -> None:
        super().__init__()
        if not callable(getattr(model, "with_latent_source", None)):
            raise TypeError(
                f"PFPLoss needs a model with a with_latent_source(source) method (pfp_rl.model.build_model), "
                f"got {type(model).__name__}. For the control loss alone use ConditionalImitationLoss."
            )
        _require(past_frames >= 1 and future_frames >= 1,
                 f"past_frames and future_frames must be >= 1, got {past_frames} and {future_frames}.")
        _require(1 <= control_horizon <= future_frames + 1,
                 f"control_horizon must be in [1, future_frames + 1 = {future_frames + 1}], got {control_horizon}.")
        _check_weights(
            fractions=dict(gamma_future=gamma_future, gamma_control=gamma_control, top_k_ratio=top_k_ratio),
            weights=dict(lambda_segmentation=lambda_segmentation, lambda_depth=lambda_depth, lambda_flow=lambda_flow,
                         lambda_future_prediction=lambda_future_prediction,
                         lambda_probabilistic=lambda_probabilistic, lambda_control=lambda_control),
        )
        _require(flow_huber_delta > 0, f"flow_huber_delta must be > 0, got {flow_huber_delta}.")
        _check_scales(control_speed_scale=control_speed_scale, control_steering_scale=control_steering_scale)
        self.control_speed_scale, self.control_steering_scale = control_speed_scale, control_steering_scale
        self.model = model.with_latent_source("future")
        self.past_frames, self.future_frames, self.control_horizon = past_frames, future_frames, control_horizon
        self.gamma_future, self.gamma_control = gamma_future, gamma_control
        self.lambda_segmentation, self.lambda_depth, self.lambda_flow = lambda_segmentation, lambda_depth, lambda_flow
        self.lambda_future_prediction = lambda_future_prediction
        self.lambda_probabilistic, self.lambda_control = lambda_probabilistic, lambda_control
        self.top_k_ratio, self.flow_huber_delta = top_k_ratio, flow_huber_delta

    @classmethod
    def from_config(cls, model: TensorDictModuleBase, config: PFPConfig) -> PFPLoss:
        """The loss with the time needs of ``config.data``, the weights of ``config.loss`` and the control
        units of ``config.control``."""
        return cls(
            model,
            past_frames=config.data.past_frames,
            future_frames=config.data.future_frames,
            control_horizon=config.data.control_horizon,
            control_speed_scale=config.control.speed_scale,
            control_steering_scale=config.control.steering_scale,
            **dataclasses.asdict(config.loss),
        )

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # no value estimator

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tk = self.tensor_keys
        td = tensordict.exclude(tk.latent)
        t, n_f = self.past_frames, self.future_frames
        future = dict(start=t, length=n_f)
        _frames(td, tk.pixels, "pixels", start=0, length=t + n_f, step_ndim=3)
        _frames(td, tk.command, "command", start=0, length=t + n_f, step_ndim=0)
        segmentation = _frames(td, tk.segmentation, "segmentation", **future, step_ndim=2)
        depth = _frames(td, tk.depth, "depth", **future, step_ndim=3)
        depth_valid = _frames(td, tk.depth_valid, "depth_valid", **future, step_ndim=3)
        flow = _frames(td, tk.flow, "flow", **future, step_ndim=3)
        flow_valid = _frames(td, tk.flow_valid, "flow_valid", **future, step_ndim=3)
        control = dict(start=t - 1, length=self.control_horizon, step_ndim=1)
        speed = _frames(td, tk.speed, "speed", **control)
        steering = _frames(td, tk.steering, "steering", **control)

        td = self.model(td)
        logits = _get(td, tk.pred_segmentation, "pred_segmentation", written_by="The model's output")
        num_classes = logits.shape[-3] if logits.ndim >= 3 else 0
        _check_output(logits, tk.pred_segmentation, (*segmentation.shape[:-2], num_classes, *segmentation.shape[-2:]))
        _require(
            int(segmentation.max()) < num_classes and int(segmentation.min()) >= -1,
            f"{tk.segmentation!r} holds classes {int(segmentation.min())}..{int(segmentation.max())} but the model "
            f"predicts {num_classes}; expected labels in [0, {num_classes - 1}] (-1 = unlabelled). "
            f"Set config.data.num_classes to match the data.",
        )
        pred_depth = _get(td, tk.pred_depth, "pred_depth", written_by="The model's output")
        _check_output(pred_depth, tk.pred_depth, tuple(depth.shape))
        pred_flow = _get(td, tk.pred_flow, "pred_flow", written_by="The model's output")
        _check_output(pred_flow, tk.pred_flow, tuple(flow.shape))

        per_image = td.batch_dims  # flatten batch and time: [*, N_f, ...] -> [N, ...]
        steps = (*td.batch_size, n_f)
        seg = top_k_cross_entropy(logits.flatten(0, per_image), segmentation.flatten(0, per_image),
                                  k_ratio=self.top_k_ratio)
        dep = scale_invariant_depth_loss(pred_depth.flatten(0, per_image), depth.flatten(0, per_image),
                                         depth_valid.flatten(0, per_image))
        flo = huber_flow_loss(pred_flow.flatten(0, per_image), flow.flatten(0, per_image),
                              flow_valid.flatten(0, per_image), delta=self.flow_huber_delta)

        def horizon(per_image_loss: Tensor) -> Tensor:  # [N] -> discounted over N_f, mean over batch
            return discounted_sum(per_image_loss.reshape(steps), self.gamma_future).mean()

        fp = self.lambda_future_prediction
        return TensorDict(
            loss_segmentation=fp * self.lambda_segmentation * horizon(seg),
            loss_depth=fp * self.lambda_depth * horizon(dep),
            loss_flow=fp * self.lambda_flow * horizon(flo),
            loss_kl=self.lambda_probabilistic * self._kl(td, like=logits),
            loss_control=self.lambda_control * _control_term(
                self, td, speed=speed, steering=steering, gamma=self.gamma_control,
                speed_scale=self.control_speed_scale, steering_scale=self.control_steering_scale),
            batch_size=[],
        )

    def _kl(self, td: TensorDictBase, *, like: Tensor) -> Tensor:
        """Batch mean of KL(F || P), or 0 when the model wrote neither distribution (deterministic)."""
        tk = self.tensor_keys
        names = ("future_loc", "future_scale", "present_loc", "present_scale")
        found = [getattr(tk, name) in td.keys(include_nested=True) for name in names]
        if not any(found):
            return torch.zeros((), dtype=like.dtype, device=like.device)
        _require(
            all(found),
            f"The model wrote only some distribution entries: "
            f"{[getattr(tk, n) for n, f in zip(names, found) if f]} of {[getattr(tk, n) for n in names]}; "
            f"the KL term needs all four (or none, for a deterministic model). Check the batch holds at "
            f"least past_frames + future_frames frames, or remap the keys with loss.set_keys(...).",
        )
        return diagonal_gaussian_kl(*(td.get(getattr(tk, name)) for name in names)).mean()


class ConditionalImitationLoss(LossModule):
    """The paper's control loss alone, for any actor on batches from an expert replay buffer.

    ``loss_control = lambda_control * mean_batch sum_{i<N_c} gamma^i [(v_{t+i} - (v_hat + i vdot_hat))^2
    + (theta_{t+i} - (theta_hat + i thetadot_hat))^2]`` with ``t = present_index``: the actor writes
    the four control outputs from whatever it reads; the targets are the expert's ``"speed"`` and
    ``"steering"`` at frames ``present_index .. present_index + control_horizon - 1``. For command-
    conditioned imitation (Codevilla et al.) the actor outputs the branch of the expert's command.

    Args:
        actor: any TensorDict module writing the ``control_*`` entries of ``tensor_keys``.
        present_index: index t of the present frame in the sequence (``config.data.present_index``).
        control_horizon: N_c, frames of the control loss.
        gamma_control: discount gamma_c in (0, 1].
        lambda_control: weight lambda_c >= 0.
        speed_scale, steering_scale: units of the errors (m/s, rad), see
            :func:`pfp_rl.loss_terms.control_loss`; 1 = the paper's raw loss.

    Shapes:
        input batch ``[*]``: ``"speed"``, ``"steering"`` [*, S, 1] with S >= present_index + N_c;
        actor outputs [*, 1] -> TensorDict with the scalar ``loss_control``, batch ``[]``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> class Head(torch.nn.Module):
        ...     def forward(self, speed):
        ...         v = speed[:, -1]
        ...         return v, torch.zeros_like(v), torch.zeros_like(v), torch.zeros_like(v)
        >>> actor = TensorDictModule(Head(), in_keys=["speed"], out_keys=[
        ...     ("control", "speed"), ("control", "acceleration"), ("control", "steering"), ("control", "steering_rate")])
        >>> loss_fn = ConditionalImitationLoss(actor, present_index=0, control_horizon=2)
        >>> batch = TensorDict(speed=torch.ones(4, 3, 1), steering=torch.zeros(4, 3, 1), batch_size=[4])
        >>> loss_fn(batch)["loss_control"]
        tensor(0.)
    """

    @dataclass
    class _AcceptedKeys:
        """Targets read from the batch and outputs written by the actor; remap with ``set_keys``."""

        speed: NestedKey = keys.SPEED
        steering: NestedKey = keys.STEERING
        control_speed: NestedKey = keys.CONTROL_SPEED
        control_acceleration: NestedKey = keys.CONTROL_ACCELERATION
        control_steering: NestedKey = keys.CONTROL_STEERING
        control_steering_rate: NestedKey = keys.CONTROL_STEERING_RATE

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(
        self,
        actor: TensorDictModuleBase,
        *,
        present_index: int,
        control_horizon: int,
        gamma_control: float = 0.7,
        lambda_control: float = 1.0,
        speed_scale: float = 1.0,
        steering_scale: float = 1.0,
    ) -> None:
        super().__init__()
        _check_scales(speed_scale=speed_scale, steering_scale=steering_scale)
        self.speed_scale, self.steering_scale = speed_scale, steering_scale
        _require(present_index >= 0, f"present_index must be >= 0, got {present_index}.")
        _require(control_horizon >= 1, f"control_horizon must be >= 1, got {control_horizon}.")
        _check_weights(fractions=dict(gamma_control=gamma_control), weights=dict(lambda_control=lambda_control))
        self.actor = actor
        self.present_index, self.control_horizon = present_index, control_horizon
        self.gamma_control, self.lambda_control = gamma_control, lambda_control

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # no value estimator

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tk, td = self.tensor_keys, tensordict.copy()
        window = dict(start=self.present_index, length=self.control_horizon, step_ndim=1)
        speed = _frames(td, tk.speed, "speed", **window)
        steering = _frames(td, tk.steering, "steering", **window)
        td = self.actor(td)
        loss = _control_term(self, td, speed=speed, steering=steering, gamma=self.gamma_control,
                             speed_scale=self.speed_scale, steering_scale=self.steering_scale)
        return TensorDict(loss_control=self.lambda_control * loss, batch_size=[])
