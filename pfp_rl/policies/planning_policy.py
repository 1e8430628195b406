"""Model-predictive control as a policy: torchrl's ``CEMPlanner`` or ``MPPIPlanner``, unmodified, over
:class:`~pfp_rl.envs.world_model.PFPWorldModelEnv`, re-planning at every step of the real env."""
from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import InteractionType, TensorDictModuleBase, set_interaction_type
from torch import nn
from torchrl.envs import EnvBase
from torchrl.modules import CEMPlanner, MPPIPlanner, ValueOperator
from torchrl.objectives.value import TDLambdaEstimator

from pfp_rl import keys
from pfp_rl.envs.ego_kinematics import EgoKinematics
from pfp_rl.envs.highway import driving_session
from pfp_rl.envs.scene_reward import SceneReward
from pfp_rl.envs.world_model import PFPWorldModelEnv
from pfp_rl.models.pfp_model import PFPModel
from pfp_rl.policies.history import HistoryPolicy


class _ZeroValue(nn.Module):
    """A value of 0 for every imagined state: MPPI then weighs candidates by imagined reward alone."""

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        return latent.new_zeros(*latent.shape[:-1], 1)


class PlanningPolicy(HistoryPolicy):
    """Model-predictive control: CEM or MPPI over imagined futures, re-planned at every step.

    Each call encodes the last T frames into a :class:`~pfp_rl.envs.world_model.PFPWorldModelEnv`
    state (one latent: the present mean with ``latent="mean"``, a sample with ``"sample"``) and runs
    torchrl's planner, unmodified, from it; the first action of the best plan is returned.

    The imagined futures must depend on the action: the model is action-conditioned
    (``future.action_conditioning``), or its flow starts from the ego's odometry and ``kinematics`` drives
    that odometry with each candidate action (:class:`~pfp_rl.envs.ego_kinematics.EgoKinematics`: the view
    then moves as the action moves the ego, and the present frame is warped along it). :meth:`for_env` sets
    ``kinematics`` from the real env wherever the model has odometry.

    With a ``prior`` (a policy, e.g. :class:`~pfp_rl.policies.ImitationPolicy`), the planner searches residuals
    on the prior's action at the present, held over the horizon, at ``residual_cost`` per unit of squared
    residual and step (one weight, or one per action dimension) (``PFPWorldModelEnv(residual_actions=True)``): its search starts at the prior's action
    and leaves it only where the imagined futures pay for it, so the world model corrects the learned policy
    instead of replacing it. The planner's residual is then held over the horizon and imagined beside the
    prior's own action; it replaces the prior only where its imagined return (its residual's cost included)
    is higher by more than ``prior_margin``: a few random candidates always differ from the prior, and
    without this test their noise would be driven wherever the imagined future is indifferent.

    Args:
        model: an action-conditioned model, or one with ``decoder.odometry`` and ``kinematics``.
        planner: "cem" (``CEMPlanner``) or "mppi" (``MPPIPlanner`` with a TD(lambda) advantage over a
            zero value, i.e. discounted imagined reward).
        horizon: planning horizon in frames (None: N_f, what the model was trained to predict).
        optim_steps, num_candidates, top_k: the planner's; temperature, gamma, lmbda: MPPI's. The defaults
            (horizon 4, 6 candidates, top 2, one iteration: 24 imagined candidate-steps) are sized for a
            5 Hz env on one CPU core with a prior, which adds its own decision and the imagined test of the
            best residual (docs/PERFORMANCE.md, section 5); torchrl's usual 64 x 10 x 3 takes seconds.
        reward: the world model's :class:`SceneReward` (use the view's: ``SceneReward.from_bev_spec``).
        kinematics: drive the odometry of the imagined futures with the candidate actions (None: the model's
            own action conditioning alone).
        prior, residual_cost, prior_margin: plan residuals on the action of this policy (see above); None:
            absolute actions. The margin is in reward units (:class:`SceneReward`: 1 is 0.1 of collision risk or
            0.5 of off-road mass on the ego's ring for one step).
        vehicle_motion: imagine the other cars at their tracked velocities where the model tracks them
            (``decoder.vehicle_motion``); off by default: on 32 tune intersection episodes it collided as often
            (9 of 32) and added 35-40 ms per decision (docs/DRIVING.md).

    Reads ``"pixels"`` [*, 3, H, W] and ``"is_init"``; writes ``"action"`` [*, 2].
    """

    def __init__(self, model: PFPModel, *, planner: Literal["cem", "mppi"] = "cem", horizon: int | None = 4,
                 optim_steps: int = 1, num_candidates: int = 6, top_k: int = 2, temperature: float = 1.0,
                 gamma: float = 0.99, lmbda: float = 0.95, latent: Literal["mean", "sample"] = "mean",
                 reward: SceneReward | None = None, kinematics: EgoKinematics | None = None,
                 prior: TensorDictModuleBase | None = None, residual_cost: float | Sequence[float] = 1.0,
                 prior_margin: float = 1.0, vehicle_motion: bool = False) -> None:
        super().__init__(model)
        if not model.io.action_conditioned and kinematics is None:
            raise ValueError(
                "PlanningPolicy needs imagined futures that depend on the action: an action-conditioned model "
                "(train with config future.action_conditioning=True), or a model with decoder.odometry and "
                "kinematics=EgoKinematics.from_env(env) (PlanningPolicy.for_env does this)."
            )
        if planner not in ("cem", "mppi"):
            raise ValueError(f"Unknown planner {planner!r}; expected 'cem' or 'mppi'.")
        if latent not in ("mean", "sample"):
            raise ValueError(f"Unknown latent mode {latent!r}; expected 'mean' or 'sample'.")
        if not 1 <= top_k <= num_candidates:
            raise ValueError(f"top_k must be in [1, num_candidates={num_candidates}], got {top_k}.")
        self.world = PFPWorldModelEnv(model, reward=reward, outputs=("segmentation", "flow"), observe_predictions=False,
                                      kinematics=kinematics, residual_actions=prior is not None,
                                      residual_cost=residual_cost, vehicle_motion=vehicle_motion)
        self.prior, self.prior_margin = prior, float(prior_margin)
        horizon = horizon or model.io.data.future_frames
        common = dict(planning_horizon=horizon, optim_steps=optim_steps, num_candidates=num_candidates, top_k=top_k)
        if planner == "cem":
            self.planner = CEMPlanner(self.world, **common)
        else:
            value = ValueOperator(_ZeroValue(), in_keys=[keys.LATENT])
            advantage = TDLambdaEstimator(gamma=gamma, lmbda=lmbda, value_network=value)
            self.planner = MPPIPlanner(self.world, advantage, temperature=temperature, **common)
        self.latent = latent
        self.in_keys = [keys.PIXELS, keys.IS_INIT] + ([keys.SPEED, keys.STEERING] if model.io.odometry else [])
        self.out_keys = [keys.ACTION]

    @classmethod
    def for_env(cls, model: PFPModel, env: EnvBase, **kwargs) -> PlanningPolicy:
        """A planner for the highway env ``env``: its view's reward, and with a model whose flow starts from the
        ego's odometry (``decoder.odometry``), the odometry driven by each candidate action under the env's
        kinematics (:meth:`EgoKinematics.from_env`); ``kwargs`` go to the constructor."""
        kwargs.setdefault("reward", SceneReward.from_bev_spec(driving_session(env).spec))
        if model.io.odometry and model.present_path is not None:
            kwargs.setdefault("kinematics", EgoKinematics.from_env(env))
        return cls(model, **kwargs)

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        pixels = self._context(tensordict)
        mode = InteractionType.DETERMINISTIC if self.latent == "mean" else InteractionType.RANDOM
        context = self._world_context(tensordict, pixels)
        if self.prior is not None:
            prior = self.prior(tensordict.clone(recurse=False)).get(keys.ACTION)
            context.set(keys.PRIOR_ACTION, prior.to(pixels.device).reshape(*pixels.shape[:-4], -1))
        with set_interaction_type(mode):
            state = self.world.reset(context)
        action = self.planner(state)[keys.ACTION]
        if self.prior is not None:
            action = context.get(keys.PRIOR_ACTION) + action * self._pays_off(state, action)
            action = action.clamp(-1.0, 1.0)
        tensordict.set(keys.ACTION, action.to(tensordict.get(keys.PIXELS).device))
        return tensordict

    def _pays_off(self, state: TensorDictBase, residual: torch.Tensor) -> torch.Tensor:
        """1 where holding ``residual`` [*, A] over the horizon imagines a return higher than the prior's own
        (residual 0) by more than ``prior_margin``, else 0: [*, 1]."""
        pair = torch.stack([torch.zeros_like(residual), residual], dim=-2)  # [*, 2, A]
        plans = pair.unsqueeze(-2).expand(*pair.shape[:-1], self.planner.planning_horizon, pair.shape[-1])
        total = self.world.plan_return(state.unsqueeze(-1).expand(*state.batch_size, 2), plans)  # [*, 2, 1]
        return (total[..., 1, :] > total[..., 0, :] + self.prior_margin).to(residual.dtype)

    def reset(self) -> None:
        """Forget the frame history, the prior's too (the next call starts a new episode)."""
        super().reset()
        if self.prior is not None and hasattr(self.prior, "reset"):
            self.prior.reset()

    def _world_context(self, tensordict: TensorDictBase, pixels: torch.Tensor) -> TensorDict:
        """The frame history, and with ``decoder.odometry`` the env's present speed and steering [*, 1] (those
        applied over the last frame) for every frame of it: the world model reads one frame's, t - 1's with
        ``decoder.odometry_controls="last"`` (exactly these), t's with ``"next"`` (the control it is about to
        choose, which these stand in for)."""
        lead = pixels.shape[:-4]
        context = TensorDict({keys.PIXELS: pixels}, batch_size=lead)
        if self.io.odometry:
            for key in (keys.SPEED, keys.STEERING):
                if key not in tensordict.keys():
                    raise ValueError(f"PlanningPolicy with an odometry model (decoder.odometry=True) reads {key!r} "
                                     f"[*, 1] from the env's observation; it holds {sorted(map(str, tensordict.keys()))}.")
                value = tensordict.get(key).to(pixels.device).reshape(*lead, 1, 1)
                context.set(key, value.expand(*lead, pixels.shape[-4], 1))
        return context


__all__ = ["PlanningPolicy"]
