"""The model's control head (conditional imitation, section 3.5) as a policy that a
``torchrl.collectors.Collector`` runs on the real env, in highway-env's continuous action.

It keeps the last T frames of ``"pixels"`` across steps (:class:`~pfp_rl.policies.history.FrameHistory`). They learn that an
episode started from torchrl's ``"is_init"`` flag, so the env needs an ``InitTracker`` transform:
``TransformedEnv(make_highway_env(...), InitTracker())`` (:func:`with_init_tracker`). At an
episode's first step the history is the first frame repeated, as the perception encoder's motion
branch treats the first frame. Both run under ``torch.no_grad`` and put the model in eval mode.

The control -> action mapping is :mod:`pfp_rl.policies.actions`.

Examples:
    >>> from torchrl.envs import InitTracker, TransformedEnv
    >>> from pfp_rl.envs.highway import make_highway_env
    >>> from pfp_rl.models import build_model
    >>> env = TransformedEnv(make_highway_env("highway", image_size=(32, 32)), InitTracker())
    >>> policy = ImitationPolicy.for_env(build_model("debug"), env)
    >>> env.rollout(3, policy)["action"].shape  # doctest: +SKIP
    torch.Size([3, 2])
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase

from pfp_rl import keys
from pfp_rl.models.pfp_model import PFPModel
from pfp_rl.policies.actions import (
    ACCELERATION_RANGE,
    STEERING_RANGE,
    AccelerationMode,
    action_ranges,
    controls_to_action,
    p_control_constants,
)
from pfp_rl.policies.history import HistoryPolicy


class ImitationPolicy(HistoryPolicy):
    """The control head of a model as a policy for highway-env's continuous action.

    Args:
        model: a trained :class:`~pfp_rl.models.PFPModel`; only perception, dynamics and the control
            head run (no future rollout).
        mode, speed_gain, lookahead, frame_rate, acceleration_range, steering_range, speed_range: the control ->
            action mapping of :func:`controls_to_action`; :meth:`for_env` reads the ranges and the frame
            rate from a highway env, the speed range as 0 to the road's speed limit (None: unbounded).
            ``speed_gain`` and ``lookahead`` default to :func:`p_control_constants` of the model's control
            horizon and ``frame_rate``.

    Reads ``"pixels"`` [*, 3, H, W], ``"command"`` [*], ``"is_init"`` and (if present; needed by a head with
    ``control.speed_input``) ``"speed"`` [*, 1]; writes ``"action"`` [*, 2] and the ``("control", ...)`` outputs [*, 1].
    """

    def __init__(self, model: PFPModel, *, mode: AccelerationMode = "p_control", speed_gain: float | None = None,
                 lookahead: float | None = None, frame_rate: float = 5.0,
                 acceleration_range: tuple[float, float] = ACCELERATION_RANGE,
                 steering_range: tuple[float, float] = STEERING_RANGE,
                 speed_range: tuple[float, float] | None = None) -> None:
        super().__init__(model)
        if mode not in ("p_control", "predicted"):
            raise ValueError(f"Unknown acceleration mode {mode!r}; expected 'p_control' or 'predicted'.")
        if speed_range is not None and not (len(speed_range) == 2 and speed_range[0] < speed_range[1]):
            raise ValueError(f"speed_range is (lowest, highest) in m/s with lowest < highest, got {speed_range!r}; "
                             "pass None for no bound.")
        derived = p_control_constants(model.io.data.control_horizon, frame_rate)
        speed_gain = derived["speed_gain"] if speed_gain is None else speed_gain
        lookahead = derived["lookahead"] if lookahead is None else lookahead
        self.mapping = dict(mode=mode, speed_gain=speed_gain, lookahead=lookahead, frame_rate=frame_rate,
                            acceleration_range=tuple(acceleration_range), steering_range=tuple(steering_range),
                            speed_range=None if speed_range is None else tuple(float(v) for v in speed_range))
        self.actor = model.control_actor()
        self.in_keys = [keys.PIXELS, keys.COMMAND, keys.IS_INIT, keys.SPEED]
        self.out_keys = [keys.ACTION, keys.CONTROL_SPEED, keys.CONTROL_ACCELERATION, keys.CONTROL_STEERING,
                         keys.CONTROL_STEERING_RATE]

    @classmethod
    def for_env(cls, model: PFPModel, env: EnvBase, **kwargs) -> ImitationPolicy:
        """A policy with the action ranges and frame rate of ``env`` (see :func:`action_ranges`)."""
        return cls(model, **{**action_ranges(env), **kwargs})

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        pixels = self._context(tensordict)
        if keys.COMMAND not in tensordict.keys():
            raise ValueError("ImitationPolicy needs the high-level 'command' [*] (int64, pfp_rl.envs.expert.COMMANDS).")
        command = tensordict.get(keys.COMMAND).reshape(pixels.shape[:-4]).to(pixels.device)
        current = tensordict.get(keys.SPEED).to(pixels.device) if keys.SPEED in tensordict.keys() else None
        inputs = {keys.PIXELS: pixels, keys.COMMAND: command}
        if keys.SPEED in self.actor.in_keys:
            if current is None:
                raise ValueError("This policy's control head reads the ego's speed (control.speed_input=True): the "
                                 "env's observation needs 'speed' [*, 1] (m/s), as make_highway_env's has.")
            inputs[keys.SPEED] = current.reshape(*pixels.shape[:-4], 1)
        out = self.actor(TensorDict(inputs, batch_size=pixels.shape[:-4]))
        speed, accel, steer, steer_rate = (out.get(k) for k in self.out_keys[1:])
        action = controls_to_action(speed, accel, steer, current_speed=current, **self.mapping)
        device = tensordict.get(keys.PIXELS).device  # outputs go back where the env's data lives
        for key, value in zip(self.out_keys, (action, speed, accel, steer, steer_rate)):
            tensordict.set(key, value.to(device))
        return tensordict


__all__ = ["ImitationPolicy"]
