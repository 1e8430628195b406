"""What an action does to the ego over one frame, as highway-env integrates it (for imagined odometry, issue 13).

highway-env's ``ContinuousAction`` maps an action in [-1, 1]^2 linearly onto an acceleration a (m/s^2) and a
front-wheel angle delta (rad) and holds them for the n = simulation_frequency / frame_rate ticks of a frame.
Each tick ``Vehicle.step`` moves the ego at its current speed, then adds a / simulation_frequency to it. A
dataset's frame records the speed averaged over the frame's ticks, each read after its tick, and the steering
zeroed below :data:`~pfp_rl.envs.expert.MIN_STEERING_SPEED` (``pfp_rl.envs.expert``), so from the speed v at
the start of a frame:

- recorded speed: ``v + (a / f) (n + 1) / (2 n)`` with f the frame rate (the mean of ``v + k a / (n f)``, k = 1..n);
- recorded steering: ``delta``, or 0 where that speed is below 1 m/s;
- speed at the next frame: ``v + a / f``.

:class:`EgoKinematics` computes these, so an odometry model calibrated on recorded speed and steering
(:class:`~pfp_rl.models.odometry_flow.OdometryFlow`) can say how the view moves under a candidate action.

Examples:
    >>> import torch
    >>> kinematics = EgoKinematics(frame_rate=5, ticks=3)
    >>> speed, steering, next_speed = kinematics(torch.tensor([[1.0, 0.5]]), torch.tensor([[10.0]]))
    >>> round(float(speed), 4), round(float(steering), 4), float(next_speed)
    (10.6667, 0.3927, 11.0)
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torchrl.envs import EnvBase

from pfp_rl.envs.expert import ACCELERATION_RANGE, MIN_STEERING_SPEED, STEERING_RANGE
from pfp_rl.envs.highway import driving_session

__all__ = ["EgoKinematics"]


def _lmap(action: torch.Tensor, bounds: tuple[float, float]) -> torch.Tensor:
    lo, hi = bounds
    return lo + (action.clamp(-1.0, 1.0) + 1.0) * (hi - lo) / 2.0


@dataclass(frozen=True)
class EgoKinematics:
    """The ego's recorded controls over one frame under an action (see the module docstring).

    Attributes:
        frame_rate: policy steps per second (f).
        ticks: simulation ticks per frame (n = simulation_frequency / frame_rate).
        acceleration_range, steering_range: ``ContinuousAction``'s (m/s^2, rad).
        min_steering_speed: below this recorded speed (m/s) the recorded steering is 0.

    Shapes:
        action [*, 2] (acceleration, steering in [-1, 1]), speed [*, 1] m/s at the frame's start ->
        (recorded speed [*, 1], recorded steering [*, 1], speed at the next frame [*, 1])
    """

    frame_rate: float = 5.0
    ticks: int = 3
    acceleration_range: tuple[float, float] = ACCELERATION_RANGE
    steering_range: tuple[float, float] = STEERING_RANGE
    min_steering_speed: float = MIN_STEERING_SPEED

    def __post_init__(self) -> None:
        if self.frame_rate <= 0 or self.ticks < 1:
            raise ValueError(f"EgoKinematics needs frame_rate > 0 and ticks >= 1, got {self.frame_rate} and {self.ticks}.")

    @classmethod
    def from_env(cls, env: EnvBase) -> EgoKinematics:
        """The kinematics of a highway env made by :func:`~pfp_rl.envs.highway.make_highway_env` (its action
        ranges, frame rate and simulation frequency)."""
        session = driving_session(env)
        if session is None:
            base = getattr(env, "base_env", env)
            raise TypeError(f"EgoKinematics.from_env needs a highway env from make_highway_env, got {type(base).__name__}.")
        simulation = int(session.env.unwrapped.config["simulation_frequency"])
        return cls(frame_rate=float(session.frame_rate), ticks=simulation // int(session.frame_rate),
                   **session.action_ranges)

    def __call__(self, action: torch.Tensor, speed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if action.shape[-1] != 2 or speed.shape[-1] != 1 or action.shape[:-1] != speed.shape[:-1]:
            raise ValueError(f"EgoKinematics takes action [*, 2] and speed [*, 1] of the same *; got "
                             f"{tuple(action.shape)} and {tuple(speed.shape)}.")
        acceleration = _lmap(action[..., :1], self.acceleration_range).to(speed.dtype)
        steering = _lmap(action[..., 1:], self.steering_range).to(speed.dtype)
        n = self.ticks
        recorded = speed + acceleration / self.frame_rate * (n + 1) / (2 * n)
        steering = torch.where(recorded.abs() >= self.min_steering_speed, steering, torch.zeros_like(steering))
        return recorded, steering, speed + acceleration / self.frame_rate
