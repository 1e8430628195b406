"""Driving policies as TensorDict modules that a ``torchrl.collectors.Collector`` runs on the real env.

* :class:`ImitationPolicy`: the model's control head (conditional imitation, section 3.5) turned into
  highway-env's continuous action.
* :class:`PlanningPolicy`: torchrl's ``CEMPlanner`` or ``MPPIPlanner`` over
  :class:`~pfp_rl.envs.world_model.PFPWorldModelEnv`, re-planning at every step.

Both keep the last T frames of ``"pixels"`` across steps (:class:`FrameHistory`). They learn that an
episode started from torchrl's ``"is_init"`` flag, so the env needs an ``InitTracker`` transform:
``TransformedEnv(make_highway_env(...), InitTracker())`` (:func:`with_init_tracker`). At an
episode's first step the history is the first frame repeated, as the perception encoder's motion
branch treats the first frame. Both run under ``torch.no_grad`` and put the model in eval mode.

Control -> action mapping (:func:`controls_to_action`). The head predicts the present speed v_hat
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

Examples:
    >>> from torchrl.envs import InitTracker, TransformedEnv
    >>> from pfp_rl.envs.highway import make_highway_env
    >>> from pfp_rl.model import build_model
    >>> env = TransformedEnv(make_highway_env("highway", image_size=(32, 32)), InitTracker())
    >>> policy = ImitationPolicy.for_env(build_model("debug"), env)
    >>> env.rollout(3, policy)["action"].shape  # doctest: +SKIP
    torch.Size([3, 2])
"""
from __future__ import annotations

from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import InteractionType, TensorDictModuleBase, set_interaction_type
from torch import nn
from torchrl.envs import EnvBase, InitTracker, TransformedEnv
from torchrl.modules import CEMPlanner, MPPIPlanner, ValueOperator
from torchrl.objectives.value import TDLambdaEstimator

from pfp_rl import keys
from pfp_rl.envs.expert import ACCELERATION_RANGE, STEERING_RANGE
from pfp_rl.envs.world_model import PFPWorldModelEnv, SceneReward
from pfp_rl.model import PFPModel

AccelerationMode = Literal["p_control", "predicted"]


def with_init_tracker(env: EnvBase) -> EnvBase:
    """``env`` with an ``InitTracker`` (adds ``"is_init"``) unless it already writes one."""
    if keys.IS_INIT in env.observation_spec.keys():
        return env
    return TransformedEnv(env, InitTracker())


def action_ranges(env: EnvBase) -> dict[str, tuple[float, float] | int]:
    """``acceleration_range``, ``steering_range`` and ``frame_rate`` of a highway env (defaults if unknown)."""
    base = env.base_env if isinstance(env, TransformedEnv) else env
    session = getattr(base, "session", None)
    if session is None:
        return {"acceleration_range": ACCELERATION_RANGE, "steering_range": STEERING_RANGE}
    return {**session.action_ranges, "frame_rate": int(session.frame_rate)}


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
) -> torch.Tensor:
    """The control head's outputs -> highway-env's normalised action (see the module docstring).

    Shapes:
        speed, acceleration (per frame), steering, current_speed: [*, 1] -> action [*, 2] in [-1, 1]
    """
    if mode == "p_control":
        v = speed if current_speed is None else current_speed.to(speed.dtype)
        accel = speed_gain * (speed + lookahead * acceleration - v)
    elif mode == "predicted":
        accel = acceleration * frame_rate
    else:
        raise ValueError(f"Unknown acceleration mode {mode!r}; expected 'p_control' or 'predicted'.")
    return torch.cat([_inverse_lmap(accel, acceleration_range), _inverse_lmap(steering, steering_range)], dim=-1)


class FrameHistory:
    """The last ``frames`` images of each env in a batch, restarted where ``is_init`` is set.

    Shapes:
        update(pixels [*, 3, H, W], is_init [*, 1] | [*] | None) -> [*, frames, 3, H, W]
    """

    def __init__(self, frames: int) -> None:
        self.frames = frames
        self.buffer: torch.Tensor | None = None

    def reset(self) -> None:
        self.buffer = None

    def update(self, pixels: torch.Tensor, is_init: torch.Tensor | None) -> torch.Tensor:
        fresh = pixels.unsqueeze(-4).expand(*pixels.shape[:-3], self.frames, *pixels.shape[-3:])
        if self.buffer is None or self.buffer.shape != fresh.shape or self.buffer.device != pixels.device:
            self.buffer = fresh.clone()
            return self.buffer
        rolled = torch.cat([self.buffer[..., 1:, :, :, :], pixels.unsqueeze(-4)], dim=-4)
        if is_init is not None:
            init = is_init.reshape(pixels.shape[:-3]).bool()[..., None, None, None, None]
            rolled = torch.where(init, fresh, rolled)
        self.buffer = rolled
        return rolled


class _HistoryPolicy(TensorDictModuleBase):
    """Shared frame-history handling of the two policies."""

    def __init__(self, model: PFPModel) -> None:
        super().__init__()
        if not isinstance(model, PFPModel):
            raise TypeError(f"Expected a PFPModel (pfp_rl.model.build_model / checkpoint.load_model), got {type(model).__name__}.")
        self.model = model.eval()
        self.config = model.config
        self.history = FrameHistory(model.config.data.past_frames)

    def reset(self) -> None:
        """Forget the frame history (the next call starts a new episode)."""
        self.history.reset()

    def _context(self, tensordict: TensorDictBase) -> torch.Tensor:
        h, w = self.config.data.image_size
        if keys.PIXELS not in tensordict.keys():
            raise ValueError(f"{type(self).__name__} reads 'pixels' [*, 3, {h}, {w}]; the input holds "
                             f"{sorted(map(str, tensordict.keys()))}.")
        pixels = tensordict.get(keys.PIXELS)
        if tuple(pixels.shape[-3:]) != (3, h, w):
            raise ValueError(f"{type(self).__name__} needs 'pixels' [*, 3, {h}, {w}] (the model's image size); got "
                             f"{tuple(pixels.shape)}. Make the env with image_size={(h, w)}.")
        if self.config.data.past_frames > 1 and keys.IS_INIT not in tensordict.keys():
            raise ValueError(
                f"{type(self).__name__} keeps a history of {self.config.data.past_frames} frames and needs "
                "'is_init' to know when an episode starts: wrap the env with "
                "pfp_rl.policies.with_init_tracker(env) (torchrl's InitTracker)."
            )
        is_init = tensordict.get(keys.IS_INIT) if keys.IS_INIT in tensordict.keys() else None
        device = next(self.model.parameters()).device  # the env may live elsewhere (CPU simulator)
        return self.history.update(pixels.to(device), None if is_init is None else is_init.to(device))


class ImitationPolicy(_HistoryPolicy):
    """The control head of a model as a policy for highway-env's continuous action.

    Args:
        model: a trained :class:`~pfp_rl.model.PFPModel`; only perception, dynamics and the control
            head run (no future rollout).
        mode, speed_gain, lookahead, frame_rate, acceleration_range, steering_range: the control ->
            action mapping of :func:`controls_to_action`; :meth:`for_env` reads the ranges and the frame
            rate from a highway env. ``speed_gain`` and ``lookahead`` default to
            :func:`p_control_constants` of the model's control horizon and ``frame_rate``.

    Reads ``"pixels"`` [*, 3, H, W], ``"command"`` [*], ``"is_init"`` and (if present) ``"speed"``
    [*, 1]; writes ``"action"`` [*, 2] and the ``("control", ...)`` outputs [*, 1].
    """

    def __init__(self, model: PFPModel, *, mode: AccelerationMode = "p_control", speed_gain: float | None = None,
                 lookahead: float | None = None, frame_rate: float = 5.0,
                 acceleration_range: tuple[float, float] = ACCELERATION_RANGE,
                 steering_range: tuple[float, float] = STEERING_RANGE) -> None:
        super().__init__(model)
        if mode not in ("p_control", "predicted"):
            raise ValueError(f"Unknown acceleration mode {mode!r}; expected 'p_control' or 'predicted'.")
        derived = p_control_constants(model.config.data.control_horizon, frame_rate)
        speed_gain = derived["speed_gain"] if speed_gain is None else speed_gain
        lookahead = derived["lookahead"] if lookahead is None else lookahead
        self.mapping = dict(mode=mode, speed_gain=speed_gain, lookahead=lookahead, frame_rate=frame_rate,
                            acceleration_range=tuple(acceleration_range), steering_range=tuple(steering_range))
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
        out = self.actor(TensorDict({keys.PIXELS: pixels, keys.COMMAND: command}, batch_size=pixels.shape[:-4]))
        speed, accel, steer, steer_rate = (out.get(k) for k in self.out_keys[1:])
        current = tensordict.get(keys.SPEED).to(pixels.device) if keys.SPEED in tensordict.keys() else None
        action = controls_to_action(speed, accel, steer, current_speed=current, **self.mapping)
        device = tensordict.get(keys.PIXELS).device  # outputs go back where the env's data lives
        for key, value in zip(self.out_keys, (action, speed, accel, steer, steer_rate)):
            tensordict.set(key, value.to(device))
        return tensordict


class _ZeroValue(nn.Module):
    """A value of 0 for every imagined state: MPPI then weighs candidates by imagined reward alone."""

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        return latent.new_zeros(*latent.shape[:-1], 1)


class PlanningPolicy(_HistoryPolicy):
    """Model-predictive control: CEM or MPPI over imagined futures, re-planned at every step.

    Each call encodes the last T frames into a :class:`~pfp_rl.envs.world_model.PFPWorldModelEnv`
    state (one latent: the present mean with ``latent="mean"``, a sample with ``"sample"``) and runs
    torchrl's planner, unmodified, from it; the first action of the best plan is returned.

    Args:
        model: an action-conditioned model (``FutureConfig.action_conditioning=True``).
        planner: "cem" (``CEMPlanner``) or "mppi" (``MPPIPlanner`` with a TD(lambda) advantage over a
            zero value, i.e. discounted imagined reward).
        horizon: planning horizon in frames (None: N_f, what the model was trained to predict).
        optim_steps, num_candidates, top_k: the planner's; temperature, gamma, lmbda: MPPI's. The defaults
            (horizon 4, 8 candidates, top 2, 2 iterations: 64 imagined candidate-steps) are sized for a
            5 Hz env on one CPU core: 153 ms per decision with the shipped planner model
            (docs/PERFORMANCE.md, section 5); torchrl's usual 64 x 10 x 3 takes seconds.
        reward: the world model's :class:`SceneReward` (use the view's: ``SceneReward.from_bev_spec``).

    Reads ``"pixels"`` [*, 3, H, W] and ``"is_init"``; writes ``"action"`` [*, 2].
    """

    def __init__(self, model: PFPModel, *, planner: Literal["cem", "mppi"] = "cem", horizon: int | None = 4,
                 optim_steps: int = 2, num_candidates: int = 8, top_k: int = 2, temperature: float = 1.0,
                 gamma: float = 0.99, lmbda: float = 0.95, latent: Literal["mean", "sample"] = "mean",
                 reward: SceneReward | None = None) -> None:
        super().__init__(model)
        if not model.config.future.action_conditioning:
            raise ValueError(
                "PlanningPolicy needs an action-conditioned model: its imagined futures must depend on the "
                "action. Train with config future.action_conditioning=True."
            )
        if planner not in ("cem", "mppi"):
            raise ValueError(f"Unknown planner {planner!r}; expected 'cem' or 'mppi'.")
        if latent not in ("mean", "sample"):
            raise ValueError(f"Unknown latent mode {latent!r}; expected 'mean' or 'sample'.")
        if not 1 <= top_k <= num_candidates:
            raise ValueError(f"top_k must be in [1, num_candidates={num_candidates}], got {top_k}.")
        self.world = PFPWorldModelEnv(model, reward=reward, outputs=("segmentation", "flow"), observe_predictions=False)
        horizon = horizon or model.config.data.future_frames
        common = dict(planning_horizon=horizon, optim_steps=optim_steps, num_candidates=num_candidates, top_k=top_k)
        if planner == "cem":
            self.planner = CEMPlanner(self.world, **common)
        else:
            value = ValueOperator(_ZeroValue(), in_keys=[keys.LATENT])
            advantage = TDLambdaEstimator(gamma=gamma, lmbda=lmbda, value_network=value)
            self.planner = MPPIPlanner(self.world, advantage, temperature=temperature, **common)
        self.latent = latent
        self.in_keys = [keys.PIXELS, keys.IS_INIT]
        self.out_keys = [keys.ACTION]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        pixels = self._context(tensordict)
        mode = InteractionType.DETERMINISTIC if self.latent == "mean" else InteractionType.RANDOM
        with set_interaction_type(mode):
            state = self.world.reset(TensorDict({keys.PIXELS: pixels}, batch_size=pixels.shape[:-4]))
        action = self.planner(state)[keys.ACTION]
        tensordict.set(keys.ACTION, action.to(tensordict.get(keys.PIXELS).device))
        return tensordict


__all__ = ["ACCELERATION_RANGE", "STEERING_RANGE", "FrameHistory", "ImitationPolicy", "PlanningPolicy",
           "action_ranges", "controls_to_action", "p_control_constants", "with_init_tracker"]
