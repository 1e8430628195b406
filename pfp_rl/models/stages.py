"""The TensorDict stages that :class:`~pfp_rl.models.PFPModel` wraps around its parts: the future rollout
from the present state, the control head on the present frame, the ego's control forecast, an optional stage,
and the latent sampler.
"""
from __future__ import annotations

from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, ProbabilisticTensorDictModule, TensorDictModule, TensorDictModuleBase
from torch import nn
from torchrl.modules import IndependentNormal

from pfp_rl import keys
from pfp_rl.models.control import ControlHead
from pfp_rl.models.ego_motion import EgoControlEnsemble
from pfp_rl.models.future import FuturePredictor

LatentSource = Literal["future", "present", "none"]
LATENT_SOURCES: tuple[str, ...] = ("future", "present", "none")


class FutureRollout(nn.Module):
    """Runs G from the present dynamics feature for N_f steps.

    Shapes:
        dynamics [*, S, C_d, h, w], latent [*, L], action [*, S, A] (only if action-conditioned)
        -> future features [*, N_f, C_d, h, w]; the action of future step i is the one taken at
        frame t + i - 1.
    """

    def __init__(self, predictor: FuturePredictor, *, present_index: int, future_frames: int) -> None:
        super().__init__()
        self.predictor = predictor
        self.present_index = present_index
        self.future_frames = future_frames

    def forward(self, dynamics: torch.Tensor, latent: torch.Tensor, action: torch.Tensor | None = None) -> torch.Tensor:
        t = self.present_index
        actions = None
        if action is not None:
            actions = action[..., t : t + self.future_frames, :]
            if actions.shape[-2] < self.future_frames:
                raise ValueError(
                    f"An action-conditioned rollout of {self.future_frames} steps needs actions for frames "
                    f"{t}..{t + self.future_frames - 1}; got 'action' of shape {tuple(action.shape)}."
                )
        return self.predictor.rollout(latent, dynamics[..., t, :, :, :], steps=self.future_frames, actions=actions)


def _present_command(command: torch.Tensor, batch_dims: int, present_index: int) -> torch.Tensor:
    """The present frame's command: [*, S'] (one per frame, S' > present_index) or [*] -> [*]."""
    return command[..., present_index] if command.ndim == batch_dims + 1 else command


class PresentControl(nn.Module):
    """The control head on z_t with the present frame's command.

    With ``detach_dynamics`` the head reads z_t without a gradient path back into the dynamics and
    perception (``config.control.detach_dynamics``).

    Shapes:
        dynamics [*, S, C_d, h, w], command [*, S'] (S' > present_index) or [*], and with the head's
        ``speed_input`` speed [*, S', 1] or [*, 1] (m/s; the present frame's is read) -> 4 tensors [*, 1]
    """

    def __init__(self, head: ControlHead, *, present_index: int, detach_dynamics: bool = False) -> None:
        super().__init__()
        self.head = head
        self.present_index = present_index
        self.detach_dynamics = detach_dynamics

    def forward(self, dynamics: torch.Tensor, command: torch.Tensor,
                speed: torch.Tensor | None = None) -> tuple[torch.Tensor, ...]:
        lead = dynamics.shape[:-4]
        command = _present_command(command, len(lead), self.present_index)
        if speed is not None and speed.ndim == len(lead) + 2:  # one speed per frame: the present's
            speed = speed[..., self.present_index, :]
        z = dynamics[..., self.present_index, :, :, :]
        out = self.head(z.detach() if self.detach_dynamics else z, command, speed)
        return tuple(out[..., i : i + 1] for i in range(out.shape[-1]))


class EgoControlForecast(nn.Module):
    """The ego's controls over the next N_f frames (:class:`~pfp_rl.models.ego_motion.EgoControlEnsemble`) from
    z_t, without a gradient path back into the dynamics, the present frame's command and the controls applied
    over the last frame (a dataset's frame t-1). With ``top_speed`` (m/s, ``decoder.forecast_top_speed``) the
    forecast's residuals on the last controls fade out linearly from ``top_speed`` to ``1.5 * top_speed``, where
    the forecast is the last controls; ``gain`` (``decoder.forecast_gain``, in [0, 1]) scales what is left of them,
    and ``speed_gain`` (``decoder.forecast_speed_gain``) the speed's once more. With ``stopped_speed`` (m/s,
    ``decoder.forecast_stopped_speed``) the speed's residuals also fade in linearly from none at that last speed
    (and below) to full at twice it.

    Shapes:
        dynamics [*, S, C_d, h, w], command [*, S'] (S' > present_index) or [*], speed and steering
        [*, S'', 1] (S'' >= present_index) -> speed, steering [*, N_f, 1]
    """

    def __init__(self, predictor: EgoControlEnsemble, *, present_index: int, top_speed: float | None = None,
                 gain: float = 1.0, speed_gain: float = 1.0, stopped_speed: float | None = None) -> None:
        super().__init__()
        self.predictor, self.present_index, self.top_speed = predictor, present_index, top_speed
        self.gain, self.speed_gain, self.stopped_speed = gain, speed_gain, stopped_speed

    def forward(self, dynamics: torch.Tensor, command: torch.Tensor, speed: torch.Tensor,
                steering: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        lead, p = dynamics.shape[:-4], self.present_index
        command = _present_command(command, len(lead), p)
        last_speed, last_steering = speed[..., p - 1, :], steering[..., p - 1, :]
        forecast = self.predictor(dynamics[..., p, :, :, :].detach(), command, last_speed, last_steering)
        if self.top_speed is None and self.gain == 1.0 and self.speed_gain == 1.0 and self.stopped_speed is None:
            return forecast
        weight = torch.full_like(last_speed, self.gain).unsqueeze(-2)
        if self.top_speed is not None:  # full residuals up to top_speed, none from 1.5 x: the last controls there
            weight = weight * _ramp(last_speed, none_at=1.5 * self.top_speed, full_at=self.top_speed).unsqueeze(-2)
        speed_weight = self.speed_gain * weight
        if self.stopped_speed is not None:  # none at or below stopped_speed, full from twice it: a waiting ego waits
            speed_weight = speed_weight * _ramp(last_speed, none_at=self.stopped_speed,
                                                full_at=2.0 * self.stopped_speed).unsqueeze(-2)
        speed_out, steering_out = forecast
        return _shrunk(speed_out, last_speed, speed_weight), _shrunk(steering_out, last_steering, weight)


def _ramp(value: torch.Tensor, *, none_at: float, full_at: float) -> torch.Tensor:
    """0 at ``none_at``, 1 at ``full_at``, linear between and flat beyond (either may be the larger)."""
    return ((value - none_at) / (full_at - none_at)).clamp(0.0, 1.0)


def _shrunk(forecast: torch.Tensor, last: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """``last`` + ``weight`` x the forecast's residual on it; forecast [*, N_f, 1], last [*, 1], weight [*, 1, 1]."""
    return last.unsqueeze(-2) + weight * (forecast - last.unsqueeze(-2))


class OptionalStage(TensorDictModuleBase):
    """Runs the wrapped module only when ``active``: views of one model share the weights."""

    def __init__(self, module: TensorDictModule, *, active: bool) -> None:
        super().__init__()
        self.module = module
        self.active = active
        self.in_keys = module.in_keys
        self.out_keys = module.out_keys

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.module(tensordict) if self.active else tensordict


class LatentSampler(TensorDictModuleBase):
    """Writes ``"latent"`` [*, L]: respects an injected one, else draws it from ``source``.

    ``"none"`` always writes zeros (the deterministic model ignores any injected latent).
    """

    def __init__(self, source: LatentSource, *, latent_dim: int) -> None:
        super().__init__()
        if source not in LATENT_SOURCES:
            raise ValueError(f"Unknown latent source {source!r}; expected one of {LATENT_SOURCES}.")
        self.source = source
        self.latent_dim = latent_dim
        self.in_keys = [] if source == "none" else [(source, "loc"), (source, "scale")]
        self.out_keys = [keys.LATENT]
        self.sampler = None
        if source != "none":
            self.sampler = ProbabilisticTensorDictModule(
                in_keys={"loc": (source, "loc"), "scale": (source, "scale")},
                out_keys=[keys.LATENT],
                distribution_class=IndependentNormal,
                default_interaction_type=InteractionType.RANDOM,
            )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        lead = tensordict.get(keys.DYNAMICS).shape[:-4]
        if self.sampler is None:
            zeros = torch.zeros(*lead, self.latent_dim, device=tensordict.device or tensordict.get(keys.DYNAMICS).device)
            return tensordict.set(keys.LATENT, zeros)
        if keys.LATENT in tensordict.keys():
            latent = tensordict.get(keys.LATENT)
            if latent.shape != (*lead, self.latent_dim):
                raise ValueError(
                    f"Injected 'latent' must have shape {(*lead, self.latent_dim)}, got {tuple(latent.shape)}."
                )
            return tensordict
        missing = [k for k in self.in_keys if k not in tensordict.keys(include_nested=True)]
        if missing:
            raise ValueError(f"Latent source {self.source!r} needs {missing}, which the model did not compute.")
        return self.sampler(tensordict)


__all__ = ["LATENT_SOURCES", "EgoControlForecast", "FutureRollout", "LatentSampler", "LatentSource", "OptionalStage",
           "PresentControl"]
