"""The control head's outputs as highway-env's continuous action.

The mapping (:func:`controls_to_action`): The head predicts the present speed v_hat
(m/s), its change per frame vdot_hat, the front-wheel steering angle theta_hat (rad) and its change.
highway-env's ``ContinuousAction`` maps an action a in [-1, 1] linearly onto a range, so:

* ``action[1] = lmap^-1(clip(theta_hat, steering_range))``: ``theta_hat / (pi/4)`` for the default
  steering range (-pi/4, pi/4) rad;
* ``action[0]`` from an acceleration in m/s^2, ``acceleration_range`` default (-5, 5):
  ``"p_control"`` (default): a P-controller towards the speed the head predicts ``lookahead`` frames
  ahead, ``a = speed_gain * (v_hat + lookahead * vdot_hat - v)`` with v the env's ``"speed"`` (v_hat
  if absent); ``"predicted"``: ``a = vdot_hat * frame_rate``.

  The P-controller's constants are derived, not tuned (:func:`p_control_constants`): the head is
  trained to extrapolate ``v_hat + i * vdot_hat`` over the control horizon ``i < N_c``, so it looks
  ``h = N_c - 1`` frames ahead and reaches that speed in those ``h`` frames: ``lookahead = h``,
  ``speed_gain = frame_rate / h`` (1/s). Then ``a = vdot_hat * frame_rate + (v_hat - v) * frame_rate / h``:
  the head's own acceleration plus a correction of its speed error over h frames (0.8 s at 5 Hz, N_c = 5).
  Both ranges and the frame rate are read off the env (:func:`action_ranges`).

  With ``speed_range`` (m/s) the speed the P-controller steers towards, ``v_hat + lookahead * vdot_hat``, is
  first clipped into that range; :func:`action_ranges` reads ``(0, the road's speed limit)`` off the env. The
  head extrapolates its speed linearly; unbounded, that line goes below 0, where highway-env's kinematics drive
  backwards, and past the road's limit (at the intersection, whose limit and expert cruise speed are 10 m/s, the
  shipped policy reached 14 m/s).

Examples:
    >>> import torch
    >>> controls_to_action(torch.tensor([[5.0]]), torch.tensor([[0.0]]), torch.tensor([[0.3927]]))
    tensor([[0.0000, 0.5000]])
"""
from __future__ import annotations

from typing import Literal

import torch
from torchrl.envs import EnvBase

from pfp_rl.envs.expert import ACCELERATION_RANGE, STEERING_RANGE
from pfp_rl.envs.highway import driving_session

AccelerationMode = Literal["p_control", "predicted"]


def action_ranges(env: EnvBase) -> dict[str, tuple[float, float] | int]:
    """``acceleration_range``, ``steering_range``, ``frame_rate`` and ``speed_range`` (from 0 to the fastest speed
    limit of the road's lanes) of a highway env (the action type's defaults and no speed range if unknown)."""
    session = driving_session(env)
    if session is None:
        return {"acceleration_range": ACCELERATION_RANGE, "steering_range": STEERING_RANGE}
    return {**session.action_ranges, "frame_rate": int(session.frame_rate), "speed_range": (0.0, session.speed_limit)}


def p_control_constants(control_horizon: int, frame_rate: float) -> dict[str, float]:
    """``speed_gain`` (1/s) and ``lookahead`` (frames) of the P-controller (see the module docstring).

    Examples:
        >>> p_control_constants(5, 5)
        {'speed_gain': 1.25, 'lookahead': 4.0}
    """
    if control_horizon < 1 or frame_rate <= 0:
        raise ValueError(f"control_horizon must be >= 1 and frame_rate > 0, got {control_horizon} and {frame_rate}.")
    ahead = float(max(control_horizon - 1, 1))
    return {"speed_gain": frame_rate / ahead, "lookahead": ahead}


def _inverse_lmap(value: torch.Tensor, bounds: tuple[float, float]) -> torch.Tensor:
    lo, hi = bounds
    return (2 * (value.clamp(lo, hi) - lo) / (hi - lo) - 1).clamp(-1.0, 1.0)


def controls_to_action(
    speed: torch.Tensor, acceleration: torch.Tensor, steering: torch.Tensor, *, current_speed: torch.Tensor | None = None,
    mode: AccelerationMode = "p_control", speed_gain: float = 1.0, lookahead: float = 1.0, frame_rate: float = 5.0,
    acceleration_range: tuple[float, float] = ACCELERATION_RANGE, steering_range: tuple[float, float] = STEERING_RANGE,
    speed_range: tuple[float, float] | None = None,
) -> torch.Tensor:
    """The control head's outputs -> highway-env's normalised action (see the module docstring).

    Shapes:
        speed, acceleration (per frame), steering, current_speed: [*, 1] -> action [*, 2] in [-1, 1]
    """
    if mode == "p_control":
        v = speed if current_speed is None else current_speed.to(speed.dtype)
        target = speed + lookahead * acceleration
        if speed_range is not None:
            target = target.clamp(*speed_range)
        accel = speed_gain * (target - v)
    elif mode == "predicted":
        accel = acceleration * frame_rate
    else:
        raise ValueError(f"Unknown acceleration mode {mode!r}; expected 'p_control' or 'predicted'.")
    return torch.cat([_inverse_lmap(accel, acceleration_range), _inverse_lmap(steering, steering_range)], dim=-1)


__all__ = ["ACCELERATION_RANGE", "STEERING_RANGE", "AccelerationMode", "action_ranges", "controls_to_action",
           "p_control_constants"]
