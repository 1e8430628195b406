"""The ego's own controls over the coming frames, forecast from what is known at t (issue 11, our departure).

In an ego-centred view the static scene moves by the inverse of the ego's motion, and the odometry
(:mod:`pfp_rl.models.odometry_flow`) turns a speed and a steering angle into that motion. Reading the controls
applied over the last frame (``decoder.odometry_controls="last"``) forecasts that the ego keeps doing what it
did; but the ego brakes behind a car, follows the lane into a bend and turns where its command says. Measured
on the 64 tuning windows with the shipped weights (docs/LEARNING.md, "The ego's own future"): the true future
controls, read step by step, lift M_perception from +10.8% to +48.2% over Repeat frame. That is the largest
error left, and one a forecaster can learn: the expert's future controls are in every training window.

:class:`EgoControlPredictor` forecasts frame t+i's speed and steering (i = 0 .. N_f - 1: what the ego applies
from t+i to t+i+1) from the present dynamics z_t (the road ahead, the cars), the high-level command (which way
at the junction) and the controls applied over the last frame, as residuals on those. It reads no earlier
controls: the rate of change they carry did not help at the junctions and cost about 2 points on a racetrack
no part was trained on (a prototype on frozen features, docs/LEARNING.md). Its last layer starts at zero, so
an untrained predictor reads exactly the last controls (the ``"last"`` model).
It is trained by its own loss (``loss_ego_controls`` of :class:`~pfp_rl.objectives.PFPLoss`, in the control
config's units) on a detached z_t: it does not change the world model's other gradients through the trunk.
Trained on the junctions, it wins there (M_perception +10.8% -> +16.1% on the tuning windows) and does not
transfer to the highway's and merge's speeds (-13.6% -> -46.3%, -59.5% -> -206.7%) unless it is held to the
training data's speeds (``decoder.forecast_top_speed``: -13.4%, -61.5%), and it costs the racetrack, never
trained on, where the junctions' habit of steering back to straight after a bend is wrong on a long curve.

:class:`EgoControlEnsemble` is the model's part: the mean of ``decoder.forecast_members`` such predictors, each
fitted on its own bootstrap of encoded training windows after the world model (``pfp-rl fit-forecast``,
:mod:`pfp_rl.training.forecast_fit`), its residuals gated by a :class:`~pfp_rl.models.familiarity.FamiliarityGate`:
they apply where z_t is like the windows they were fitted on and fall back to the last controls elsewhere.

Shapes:
    z [*, C_d, h, w], command [*] (int), speed and steering [*, 1] (applied over the last frame, m/s and rad)
    -> speed, steering [*, N_f, 1]
"""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from pfp_rl.models.familiarity import FamiliarityGate

__all__ = ["EgoControlEnsemble", "EgoControlPredictor"]


class EgoControlPredictor(nn.Module):
    """Frame t+i's speed and steering, i < ``future_frames``, as residuals on the last applied ones.

    Args:
        in_channels: C_d, the dynamics' channels.
        future_frames: N_f.
        num_commands: size of the command one-hot.
        speed_scale, steering_scale: the units it works in (``control.speed_scale``, ``steering_scale``).
        channels, hidden, pool_size: width of its two stride-2 convolutions, of its two dense layers, and the
            grid the convolved map is pooled to (where things are in the view matters: the bend ahead).

    Examples:
        >>> head = EgoControlPredictor(8, future_frames=3, num_commands=4)
        >>> speed, steering = head(torch.zeros(1, 8, 8, 8), torch.tensor([0]), torch.full((1, 1), 5.0),
        ...                        torch.zeros(1, 1))
        >>> speed.squeeze(-1).tolist()  # untrained: the last applied speed at every step
        [[5.0, 5.0, 5.0]]
    """

    def __init__(self, in_channels: int, *, future_frames: int, num_commands: int,
                 speed_scale: float = 1.0, steering_scale: float = 1.0, channels: int = 32, hidden: int = 256,
                 pool_size: int = 4) -> None:
        super().__init__()
        if future_frames < 1:
            raise ValueError(f"future_frames must be >= 1, got {future_frames}.")
        self.future_frames, self.num_commands = future_frames, num_commands
        self.register_buffer("scales", torch.tensor([float(speed_scale), float(steering_scale)]), persistent=False)
        self.encoder = nn.Sequential(
            nn.Conv2d(in_channels, channels, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(channels, channels, 3, stride=2, padding=1), nn.ReLU(),
            nn.AdaptiveAvgPool2d(pool_size), nn.Flatten())
        self.dense = nn.Sequential(nn.Linear(channels * pool_size ** 2 + num_commands + 2, hidden), nn.ReLU(),
                                   nn.Linear(hidden, hidden), nn.ReLU())
        self.residual = nn.Linear(hidden, 2 * future_frames)
        self._zero_residual()

    def reset_parameters(self) -> None:
        """Fresh weights from torch's global generator, the last layer zero: the forecast is the last controls."""
        for layer in (*self.encoder, *self.dense):
            if hasattr(layer, "reset_parameters"):
                layer.reset_parameters()
        self._zero_residual()

    def _zero_residual(self) -> None:
        nn.init.zeros_(self.residual.weight)
        nn.init.zeros_(self.residual.bias)

    def forward(self, z: torch.Tensor, command: torch.Tensor, speed: torch.Tensor,
                steering: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        lead = z.shape[:-3]
        if tuple(speed.shape) != (*lead, 1) or tuple(steering.shape) != (*lead, 1):
            raise ValueError(f"EgoControlPredictor reads the controls applied over the last frame: speed and steering "
                             f"[*, 1] = {(*lead, 1)}, got {tuple(speed.shape)} and {tuple(steering.shape)}.")
        last = torch.cat([speed, steering], dim=-1).to(z.dtype)  # [*, 2]
        one_hot = F.one_hot(command.long().reshape(lead), self.num_commands).to(z.dtype)
        x = torch.cat([self.encoder(z.reshape(-1, *z.shape[-3:])).reshape(*lead, -1), one_hot, last / self.scales],
                      dim=-1)
        future = last.unsqueeze(-2) + self.residual(self.dense(x)).unflatten(-1, (self.future_frames, 2)) * self.scales
        return future[..., :1], future[..., 1:]


class EgoControlEnsemble(nn.Module):
    """The mean forecast of ``members`` :class:`EgoControlPredictor` s, its residuals on the last applied controls
    times a :class:`~pfp_rl.models.familiarity.FamiliarityGate` of z_t (1 everywhere until fitted). Untrained, it
    is the last controls; one member, ungated, is that member's forecast exactly.

    Args:
        in_channels: C_d, the dynamics' channels.
        members: how many predictors are averaged (each fitted on its own bootstrap of the windows).
        **predictor: the members' arguments (:class:`EgoControlPredictor`).

    Examples:
        >>> ensemble = EgoControlEnsemble(8, members=3, future_frames=2, num_commands=4)
        >>> speed, steering = ensemble(torch.zeros(1, 8, 8, 8), torch.tensor([0]), torch.full((1, 1), 5.0),
        ...                            torch.zeros(1, 1))
        >>> speed.squeeze(-1).tolist()
        [[5.0, 5.0]]
    """

    def __init__(self, in_channels: int, *, members: int = 1, **predictor) -> None:
        super().__init__()
        if members < 1:
            raise ValueError(f"An ensemble has members >= 1, got {members}.")
        self.members = nn.ModuleList(EgoControlPredictor(in_channels, **predictor) for _ in range(members))
        self.familiarity = FamiliarityGate(in_channels)

    def forward(self, z: torch.Tensor, command: torch.Tensor, speed: torch.Tensor,
                steering: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        forecasts = [member(z, command, speed, steering) for member in self.members]
        mean = tuple(torch.stack(values).mean(0) for values in zip(*forecasts))
        if not self.familiarity.fitted:
            return mean
        weight = self.familiarity(z).reshape(*z.shape[:-3], 1, 1)
        lasts = (x.unsqueeze(-2).to(m.dtype) for x, m in zip((speed, steering), mean))
        return tuple(last + weight * (m - last) for m, last in zip(mean, lasts))
