"""Model-predictive control as a policy: torchrl's ``CEMPlanner`` or ``MPPIPlanner``, unmodified, over
:class:`~pfp_rl.envs.world_model.PFPWorldModelEnv`, re-planning at every step of the real env."""
from __future__ import annotations

from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import InteractionType, set_interaction_type
from torch import nn
from torchrl.modules import CEMPlanner, MPPIPlanner, ValueOperator
from torchrl.objectives.value import TDLambdaEstimator

from pfp_rl import keys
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
        if not model.io.action_conditioned:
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

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        pixels = self._context(tensordict)
        mode = InteractionType.DETERMINISTIC if self.latent == "mean" else InteractionType.RANDOM
        with set_interaction_type(mode):
            state = self.world.reset(self._world_context(tensordict, pixels))
        action = self.planner(state)[keys.ACTION]
        tensordict.set(keys.ACTION, action.to(tensordict.get(keys.PIXELS).device))
        return tensordict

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
