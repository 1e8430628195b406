"""The paper's training losses (section 3.6) as TorchRL ``LossModule``s.

:class:`PFPLoss` trains the whole network: future segmentation, depth and flow, the KL between
the future and present distributions, and the control head. :class:`~pfp_rl.objectives.ConditionalImitationLoss`
(``imitation_loss.py``) is the control term alone. The per-term tensor functions live in
:mod:`pfp_rl.objectives.terms`, the batch checks in :mod:`pfp_rl.objectives.batch_checks`.

Both read a TensorDict of batch ``[*]`` (usually ``[B]``) whose entries hold ``S`` consecutive
frames in the first feature dim, e.g. ``"pixels"`` ``[*, S, 3, H, W]`` (see :mod:`pfp_rl.keys`),
and return a TensorDict of scalar ``loss_*`` entries whose sum is the total loss. The input is not
modified: the network runs on a shallow copy.

Examples:
    >>> from pfp_rl.config import PFPConfig
    >>> from pfp_rl.models import build_model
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
from pfp_rl.objectives.batch_checks import (
    check_output,
    check_scales,
    check_weights,
    control_term,
    entry,
    require,
    time_window,
)
from pfp_rl.objectives.terms import (
    diagonal_gaussian_kl,
    discounted_sum,
    ego_control_loss,
    huber_flow_loss,
    scale_invariant_depth_loss,
    top_k_cross_entropy,
)

if TYPE_CHECKING:
    from pfp_rl.config.pfp_config import PFPConfig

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
    - ``loss_control`` = lambda_c * L_c (:func:`pfp_rl.objectives.terms.control_loss`)
    - ``loss_ego_controls`` = lambda_ego * :func:`pfp_rl.objectives.terms.ego_control_loss` of the forecast ego
      controls against the expert's at frames ``T - 1 .. T - 2 + N_f``; only for a model that forecasts them
      (``decoder.odometry_controls="predicted"``, our addition)

    Args:
        model: the network as a TensorDict module with a ``with_latent_source(source)`` method
            (``pfp_rl.models.build_model``).
        past_frames: T, context frames including the present one.
        future_frames: N_f, predicted frames.
        control_horizon: N_c, future steps of the control loss, in [1, N_f + 1].
        gamma_future, lambda_segmentation, lambda_depth, lambda_flow, lambda_future_prediction,
        lambda_probabilistic, gamma_control, lambda_control: the paper's gamma_f, lambda_s,
            lambda_d, lambda_f, lambda_fp, lambda_p, gamma_c, lambda_c (defaults are the paper's).
        lambda_ego_controls: weight of the forecast ego controls' loss (not in the paper).
        top_k_ratio: fraction of hardest pixels kept by the top-k cross-entropy (not in the paper).
        flow_huber_delta: Huber threshold of the flow loss, in pixels (not in the paper).
        control_speed_scale, control_steering_scale: units of the control errors (m/s, rad); 1 is the
            paper's raw loss, the data's standard deviations normalise it (``config.control``).

    Shapes:
        input batch ``[*]``: ``"pixels"`` [*, S, 3, H, W], ``("labels", "segmentation")`` [*, S, H, W],
        ``("labels", "depth"|"depth_valid")`` [*, S, 1, H, W], ``("labels", "flow")`` [*, S, 2, H, W],
        ``("labels", "flow_valid")`` [*, S, 1, H, W], ``"speed"``, ``"steering"`` [*, S, 1],
        ``"command"`` [*, S], with S >= T + N_f -> TensorDict of five scalars (six with the ego forecast),
        batch ``[]``.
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
        ego_speed: NestedKey = keys.EGO_SPEED
        ego_steering: NestedKey = keys.EGO_STEERING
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
        lambda_ego_controls: float = 1.0,
        top_k_ratio: float = 0.25,
        flow_huber_delta: float = 1.0,
        control_speed_scale: float = 1.0,
        control_steering_scale: float = 1.0,
    ) -> None:
        super().__init__()
        if not callable(getattr(model, "with_latent_source", None)):
            raise TypeError(
                f"PFPLoss needs a model with a with_latent_source(source) method (pfp_rl.models.build_model), "
                f"got {type(model).__name__}. For the control loss alone use ConditionalImitationLoss."
            )
        require(past_frames >= 1 and future_frames >= 1,
                 f"past_frames and future_frames must be >= 1, got {past_frames} and {future_frames}.")
        require(1 <= control_horizon <= future_frames + 1,
                 f"control_horizon must be in [1, future_frames + 1 = {future_frames + 1}], got {control_horizon}.")
        check_weights(
            fractions=dict(gamma_future=gamma_future, gamma_control=gamma_control, top_k_ratio=top_k_ratio),
            weights=dict(lambda_segmentation=lambda_segmentation, lambda_depth=lambda_depth, lambda_flow=lambda_flow,
                         lambda_future_prediction=lambda_future_prediction,
                         lambda_probabilistic=lambda_probabilistic, lambda_control=lambda_control,
                         lambda_ego_controls=lambda_ego_controls),
        )
        require(flow_huber_delta > 0, f"flow_huber_delta must be > 0, got {flow_huber_delta}.")
        check_scales(control_speed_scale=control_speed_scale, control_steering_scale=control_steering_scale)
        self.control_speed_scale, self.control_steering_scale = control_speed_scale, control_steering_scale
        self.model = model.with_latent_source("future")
        self.past_frames, self.future_frames, self.control_horizon = past_frames, future_frames, control_horizon
        self.gamma_future, self.gamma_control = gamma_future, gamma_control
        self.lambda_segmentation, self.lambda_depth, self.lambda_flow = lambda_segmentation, lambda_depth, lambda_flow
        self.lambda_future_prediction = lambda_future_prediction
        self.lambda_probabilistic, self.lambda_control = lambda_probabilistic, lambda_control
        self.lambda_ego_controls = lambda_ego_controls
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
        time_window(td, tk.pixels, "pixels", start=0, length=t + n_f, step_ndim=3)
        time_window(td, tk.command, "command", start=0, length=t + n_f, step_ndim=0)
        segmentation = time_window(td, tk.segmentation, "segmentation", **future, step_ndim=2)
        depth = time_window(td, tk.depth, "depth", **future, step_ndim=3)
        depth_valid = time_window(td, tk.depth_valid, "depth_valid", **future, step_ndim=3)
        flow = time_window(td, tk.flow, "flow", **future, step_ndim=3)
        flow_valid = time_window(td, tk.flow_valid, "flow_valid", **future, step_ndim=3)
        control = dict(start=t - 1, length=self.control_horizon, step_ndim=1)
        speed = time_window(td, tk.speed, "speed", **control)
        steering = time_window(td, tk.steering, "steering", **control)

        td = self.model(td)
        logits = entry(td, tk.pred_segmentation, "pred_segmentation", written_by="The model's output")
        num_classes = logits.shape[-3] if logits.ndim >= 3 else 0
        check_output(logits, tk.pred_segmentation, (*segmentation.shape[:-2], num_classes, *segmentation.shape[-2:]))
        require(
            int(segmentation.max()) < num_classes and int(segmentation.min()) >= -1,
            f"{tk.segmentation!r} holds classes {int(segmentation.min())}..{int(segmentation.max())} but the model "
            f"predicts {num_classes}; expected labels in [0, {num_classes - 1}] (-1 = unlabelled). "
            f"Set config.data.num_classes to match the data.",
        )
        pred_depth = entry(td, tk.pred_depth, "pred_depth", written_by="The model's output")
        check_output(pred_depth, tk.pred_depth, tuple(depth.shape))
        pred_flow = entry(td, tk.pred_flow, "pred_flow", written_by="The model's output")
        check_output(pred_flow, tk.pred_flow, tuple(flow.shape))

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
        losses = TensorDict(
            loss_segmentation=fp * self.lambda_segmentation * horizon(seg),
            loss_depth=fp * self.lambda_depth * horizon(dep),
            loss_flow=fp * self.lambda_flow * horizon(flo),
            loss_kl=self.lambda_probabilistic * self._kl(td, like=logits),
            loss_control=self.lambda_control * control_term(
                self, td, speed=speed, steering=steering, gamma=self.gamma_control,
                speed_scale=self.control_speed_scale, steering_scale=self.control_steering_scale),
            batch_size=[],
        )
        if tk.ego_speed in td.keys(include_nested=True):
            losses.set("loss_ego_controls", self.lambda_ego_controls * self._ego_controls(tensordict, td))
        return losses

    def _ego_controls(self, batch: TensorDictBase, td: TensorDictBase) -> Tensor:
        """Batch mean of :func:`ego_control_loss` against the expert's controls of frames T - 1 .. T - 2 + N_f."""
        tk, n_f = self.tensor_keys, self.future_frames
        window = dict(start=self.past_frames - 1, length=n_f, step_ndim=1)
        target = [time_window(batch, getattr(tk, name), name, **window) for name in ("speed", "steering")]
        forecast = []
        for name in ("ego_speed", "ego_steering"):
            value = entry(td, getattr(tk, name), name, written_by="The model's output")
            check_output(value, getattr(tk, name), (*td.batch_size, n_f, 1))
            forecast.append(value)
        return ego_control_loss(*forecast, *target, speed_scale=self.control_speed_scale,
                                steering_scale=self.control_steering_scale).mean()

    def _kl(self, td: TensorDictBase, *, like: Tensor) -> Tensor:
        """Batch mean of KL(F || P), or 0 when the model wrote neither distribution (deterministic)."""
        tk = self.tensor_keys
        names = ("future_loc", "future_scale", "present_loc", "present_scale")
        found = [getattr(tk, name) in td.keys(include_nested=True) for name in names]
        if not any(found):
            return torch.zeros((), dtype=like.dtype, device=like.device)
        require(
            all(found),
            f"The model wrote only some distribution entries: "
            f"{[getattr(tk, n) for n, f in zip(names, found) if f]} of {[getattr(tk, n) for n in names]}; "
            f"the KL term needs all four (or none, for a deterministic model). Check the batch holds at "
            f"least past_frames + future_frames frames, or remap the keys with loss.set_keys(...).",
        )
        return diagonal_gaussian_kl(*(td.get(getattr(tk, name)) for name in names)).mean()


__all__ = ["PFPLoss"]
