"""The future predictor as a TorchRL world model: imagined rollouts and planning (CEM, MPPI).

:class:`PFPWorldModelEnv` subclasses ``torchrl.envs.ModelBasedEnvBase`` (not ``WorldModelEnv``,
whose action-spec expansion is broken in torchrl 0.14.1). Its batch size is ``[]`` and it accepts
any leading batch dims, as torchrl's planners need (they add a candidate dim and never reset).

* **reset** takes a *context*: ``"pixels"`` [*, T', 3, H, W] with T' >= T past frames (the last T
  are used; a ``"command"`` may be there too and is ignored, the future predictor does not read
  it). It encodes z_t with the model's perception and dynamics and draws the latent from the
  present distribution, one per batch element: a batch of K copies of one context gives K futures.
  Under ``set_interaction_type(DETERMINISTIC)`` the latent is the present mean; a ``"latent"``
  [*, L] in the context is used as given (same latent, same rollout). The latent stays fixed.
* **step** reads ``"action"`` [*, 2] (acceleration, steering, in [-1, 1]) and advances the future
  predictor one step; the observation carries the recurrent state ``"hidden"`` [*, D, C_d, h, w],
  the ``"latent"`` and the decoded predictions ``("prediction", "segmentation" | "depth" | "flow")``
  [*, K, H, W] / [*, 1, H, W] / [*, 2, H, W] (logits, metres, pixels). At reset nothing has been
  imagined yet: the predictions are zeros. With ``observe_predictions=False`` (what planners use)
  the predictions only feed the reward and are left out of the observation.
* **reward and done** come from the predicted scene, see :class:`~pfp_rl.envs.scene_reward.SceneReward`.
* **action-driven odometry** (``kinematics=``, a model with ``decoder.odometry``): each step's rigid flow is
  the one of the speed and steering the action gives over the frame
  (:class:`~pfp_rl.envs.ego_kinematics.EgoKinematics`, :class:`~pfp_rl.envs.imagination.ActionOdometryImaginationStep`),
  not the last observed controls', so the imagined view moves as the candidate action moves the ego, and
  the ego's speed rides along in ``("anchor", "speed")`` [*, 1] (at reset: the context's last ``"speed"``).
  A model that is not action-conditioned then still imagines futures that depend on the action.
* **the ego's forecast controls** (a model with ``decoder.odometry_controls="predicted"``, without ``kinematics``):
  reset forecasts the ego's controls over the next N_f frames from the context (its ``"command"``, ``"speed"``
  and ``"steering"``) and step i moves the view along the i-th (the last one's beyond N_f), as the model's own
  forecast does; ``("anchor", "ego_flows")`` [*, N_f, 2, H, W] and ``("anchor", "step")`` [*, 1] ride along.
* **residual actions** (``residual_actions=True``): the context carries a ``"prior_action"`` [*, 2] (a learned
  policy's action at the present, say) and each step's ``"action"`` is a residual on it: the world model
  executes ``clamp(prior + action, -1, 1)`` and the step pays ``sum_i residual_cost_i * action_i^2`` (one weight,
  or one per action dimension: acceleration, steering). torchrl's
  planners start their search at action 0, so they then start at the prior and leave it only where the
  imagined future pays for it.

Examples:
    >>> import torch
    >>> from pfp_rl.config import PFPConfig
    >>> from pfp_rl.models import build_model
    >>> cfg = PFPConfig.preset("debug").replace(future={"action_conditioning": True})
    >>> env = PFPWorldModelEnv(build_model(cfg).eval())
    >>> context = {"pixels": torch.zeros(8, 3, 3, 32, 32, dtype=torch.uint8)}  # K = 8 futures
    >>> td = env.rollout(4, tensordict=env.reset(context))
    >>> td["next", "prediction", "segmentation"].shape
    torch.Size([8, 4, 6, 32, 32])
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs import ModelBasedEnvBase

from pfp_rl import keys
from pfp_rl.envs.bev import BEVSpec
from pfp_rl.envs.ego_kinematics import EgoKinematics
from pfp_rl.envs.imagination import (
    PREDICTIONS,
    ActionOdometryImaginationStep,
    AnchoredImaginationStep,
    ForecastEgoImaginationStep,
    ImaginationStep,
)
from pfp_rl.envs.scene_reward import SceneReward
from pfp_rl.models.pfp_model import PFPModel

ANCHOR_KEYS = (keys.ANCHOR_PRESENT, keys.ANCHOR_KEEP, keys.ANCHOR_OBSERVED_FLOW, keys.ANCHOR_DISPLACEMENT)


def _as_context(context: TensorDictBase | Mapping | None) -> TensorDictBase | None:
    if context is None or isinstance(context, TensorDictBase):
        return context
    if not isinstance(context, Mapping) or keys.PIXELS not in context:
        raise ValueError(
            f"A world-model context must be a TensorDict or dict holding 'pixels' [*, T, 3, H, W]; got "
            f"{type(context).__name__}{' with keys ' + str(sorted(map(str, context))) if isinstance(context, Mapping) else ''}."
        )
    pixels = torch.as_tensor(context[keys.PIXELS])
    return TensorDict(dict(context), batch_size=pixels.shape[: max(pixels.ndim - 4, 0)])


class PFPWorldModelEnv(ModelBasedEnvBase):
    """Imagined futures of a :class:`~pfp_rl.models.PFPModel` as a torchrl env (see the module docstring).

    Args:
        model: the trained model (call ``.eval()``: BatchNorm in train mode would couple the rollouts
            of a batch). Its parts are used, not copied.
        context: a default context for :meth:`reset` calls without one (``check_env_specs``, planners'
            callers); also settable with :meth:`set_context`.
        reward: the :class:`SceneReward`; default ``SceneReward.from_bev_spec(BEVSpec(image_size))``
            (1 m/px). Pass the one of the view you drive in: ``SceneReward.from_bev_spec(env.session.spec)``.
        outputs: which predictions to decode (a subset of :data:`PREDICTIONS`); planners need only
            "segmentation" and "flow" for the default reward, and decoding is most of a step's cost.
        observe_predictions: keep the decoded predictions in the observation (pictures, drive
            metrics). With False they feed the reward and are dropped, so a rollout does not copy
            [*, H, C, H, W] maps: planners read only the reward (:class:`~pfp_rl.policies.PlanningPolicy`
            sets False; docs/PERFORMANCE.md has the measured gain).
        kinematics: with a model whose flow starts from the ego's odometry, drive that odometry with each
            step's action (see the module docstring), e.g. ``EgoKinematics.from_env(real_env)``; None: the
            odometry reads the context's controls, as in training.
        residual_actions, residual_cost: see the module docstring.
        vehicle_motion: where the model's present path tracks the other cars (``decoder.vehicle_motion``), move
            them at their velocities in the imagined frames, as the model does; False moves them with the scene,
            which is cheaper (:class:`~pfp_rl.policies.PlanningPolicy` plans so, docs/DRIVING.md).
        device: defaults to the model's.
    """

    def __init__(self, model: PFPModel, *, context: TensorDictBase | Mapping | None = None,
                 reward: SceneReward | None = None, outputs: Sequence[str] = PREDICTIONS,
                 observe_predictions: bool = True, kinematics: EgoKinematics | None = None,
                 residual_actions: bool = False, residual_cost: float | Sequence[float] = 1.0,
                 vehicle_motion: bool = True, device: torch.device | str | None = None) -> None:
        if not isinstance(model, PFPModel):
            raise TypeError(f"PFPWorldModelEnv needs a PFPModel from pfp_rl.models.build_model, got {type(model).__name__}.")
        cost = torch.as_tensor(residual_cost, dtype=torch.float32).flatten()
        if cost.numel() not in (1, model.io.action_dim) or bool((cost < 0).any()):
            raise ValueError(f"residual_cost must be one weight >= 0 or one per action dimension "
                             f"({model.io.action_dim}), got {residual_cost}.")
        unknown = [o for o in outputs if o not in PREDICTIONS]
        if unknown or not outputs:
            raise ValueError(f"outputs must be a non-empty subset of {PREDICTIONS}, got {tuple(outputs)}.")
        if "segmentation" not in outputs:
            raise ValueError(f"outputs must include 'segmentation' (the reward reads it), got {tuple(outputs)}.")
        io = model.io
        outputs = tuple(o for o in PREDICTIONS if o in outputs)
        if device is None:
            device = next(model.parameters()).device
        reward = reward if reward is not None else SceneReward.from_bev_spec(BEVSpec(tuple(io.data.image_size)))
        pred_keys = [(keys.PREDICTION, o) for o in outputs]
        action_in = [keys.ACTION] if io.action_conditioned else []
        present_path = model.present_path
        tracks_vehicles = present_path is not None and present_path.vehicle_motion is not None and vehicle_motion
        if kinematics is not None and (present_path is None or present_path.odometry is None):
            raise ValueError("kinematics= drives the odometry of the model's present path with the action, but "
                             "this model has none (decoder.present_path and decoder.odometry must be True).")
        if present_path is None:
            step = TensorDictModule(ImaginationStep(model.future_predictor, model.decoders, outputs=outputs),
                                    in_keys=[keys.HIDDEN, keys.LATENT, *action_in], out_keys=[keys.HIDDEN, *pred_keys])
        else:  # the anchor rides along in the observation, the displacement grows step by step
            anchored_in = {"hidden": keys.HIDDEN, "latent": keys.LATENT, "step": keys.ANCHOR_STEP,
                           **{key[1]: key for key in ANCHOR_KEYS}}
            if tracks_vehicles:
                anchored_in.update(vehicles=keys.ANCHOR_VEHICLES, vehicle_velocity=keys.ANCHOR_VEHICLE_VELOCITY)
            out_keys = [keys.HIDDEN, keys.ANCHOR_DISPLACEMENT, keys.ANCHOR_STEP]
            if kinematics is not None:
                module = ActionOdometryImaginationStep(model.future_predictor, present_path, kinematics, outputs=outputs)
                anchored_in.update(speed=keys.ANCHOR_SPEED, action=keys.ACTION)
                out_keys.append(keys.ANCHOR_SPEED)
            elif io.ego_forecast:
                module = ForecastEgoImaginationStep(model.future_predictor, present_path, outputs=outputs)
                anchored_in.update(ego_flows=keys.ANCHOR_EGO_FLOWS)
            else:
                module = AnchoredImaginationStep(model.future_predictor, present_path, outputs=outputs)
            if action_in and kinematics is None:
                anchored_in.update(action=keys.ACTION)
            step = TensorDictModule(module, in_keys=anchored_in, out_keys=[*out_keys, *pred_keys])
        world_model = TensorDictSequential(
            step,
            TensorDictModule(reward, in_keys=[keys.PRED_SEGMENTATION] + ([keys.PRED_FLOW] if "flow" in outputs else []),
                             out_keys=[keys.REWARD, keys.TERMINATED, keys.COLLISION_RISK, keys.OFF_ROAD_MASS, keys.PROGRESS]),
            _DoneFromTerminated(),
        )
        super().__init__(world_model, device=device, batch_size=torch.Size([]))
        self.tracks_vehicles = tracks_vehicles
        self.io, self.outputs, self.observe_predictions = io, outputs, bool(observe_predictions)
        self.kinematics = kinematics
        self.residual_actions = bool(residual_actions)
        self.residual_cost = cost.to(self.device)  # [1] or [A]
        if self.residual_actions and not self.action_conditioned:
            raise ValueError("residual_actions=True plans residuals on a prior action, but this world model's futures "
                             "do not depend on the action: use an action-conditioned model or kinematics=.")
        self.reward_module = reward
        self._anchoring = (present_path,)  # a stage of the world model already: not registered twice
        self._encoder = model.latent_encoder()
        # the model's ego-control stage, when the view moves along its forecast (not registered twice either)
        self._ego_forecast = (model.ego_control_forecast() if kinematics is None else None,)
        self._predictor = model.future_predictor
        self.set_context(context)
        self._make_specs()

    def _make_specs(self) -> None:
        io = self.io
        h, w = io.data.image_size
        k = io.data.num_classes
        channels = {"segmentation": k, "depth": 1, "flow": 2}
        observation = {
            keys.HIDDEN: Unbounded(io.hidden_shape),
            keys.LATENT: Unbounded((io.latent_dim,)),
            keys.IMAGINED: Composite({k[1]: Unbounded((1,)) for k in (keys.COLLISION_RISK, keys.OFF_ROAD_MASS, keys.PROGRESS)}),
        }
        if self._anchoring[0] is not None:
            tracked = self._anchoring[0].vehicle_motion if self.tracks_vehicles else None
            observation[keys.ANCHOR] = Composite({
                "present": Unbounded((k + 1, h, w)), "keep": Unbounded((1, h, w)),
                "observed_flow": Unbounded((2, h, w)), "displacement": Unbounded((2, h, w)),
                "step": Unbounded((1,), dtype=torch.int64),
                **({"speed": Unbounded((1,))} if self.kinematics is not None else {}),
                **({"ego_flows": Unbounded((io.data.future_frames, 2, h, w))} if self._ego_forecast[0] is not None
                   else {}),
                **({"vehicles": Unbounded((tracked.max_components, h, w)),
                    "vehicle_velocity": Unbounded((tracked.max_components, 2))} if tracked is not None else {})})
        if self.residual_actions:
            observation[keys.PRIOR_ACTION] = Bounded(-1.0, 1.0, (io.action_dim,))
        if self.observe_predictions:  # torchrl's step keeps the observation spec's keys only
            observation[keys.PREDICTION] = Composite({o: Unbounded((channels[o], h, w)) for o in self.outputs})
        self.observation_spec = Composite(observation, device=self.device)
        self.action_spec = Bounded(-1.0, 1.0, (io.action_dim,), device=self.device)
        self.reward_spec = Unbounded((1,), device=self.device)
        self.done_spec = Composite(
            {keys.DONE: Binary(1, (1,), dtype=torch.bool), keys.TERMINATED: Binary(1, (1,), dtype=torch.bool)},
            device=self.device,
        )

    @property
    def action_conditioned(self) -> bool:
        """Whether the imagined futures depend on the action: an action-conditioned future predictor, or the
        odometry driven by it (``kinematics``)."""
        return self.io.action_conditioned or self.kinematics is not None

    def set_context(self, context: TensorDictBase | Mapping | None) -> None:
        """The context used by :meth:`reset` calls that pass none (checked now)."""
        context = _as_context(context)
        if context is not None:
            self._check_context(context)
        self._context = context

    def _check_context(self, context: TensorDictBase) -> torch.Tensor:
        data = self.io.data
        h, w = data.image_size
        t = data.past_frames
        if keys.PIXELS not in context.keys():
            raise ValueError(
                f"The world-model context needs 'pixels' [*, T>={t}, 3, {h}, {w}] (uint8 or float in [0, 1]); "
                f"it holds {sorted(map(str, context.keys(True, True)))}. Pass the last {t} frames of the real env."
            )
        pixels = context.get(keys.PIXELS)
        batch = tuple(context.batch_size)
        if pixels.ndim != len(batch) + 4 or tuple(pixels.shape[-3:]) != (3, h, w) or pixels.shape[-4] < t:
            raise ValueError(
                f"The world-model context's 'pixels' must be [*batch, T, 3, {h}, {w}] with batch "
                f"{batch} and T >= past_frames = {t}; got {tuple(pixels.shape)}. Stack the last {t} frames "
                f"in dim -4 (e.g. torch.stack(frames, -4)) at the model's image size {h}x{w}."
            )
        if self.io.odometry:
            for key in (keys.SPEED, keys.STEERING):
                value = context.get(key, None)
                if value is None or tuple(value.shape) != (*batch, pixels.shape[-4], 1):
                    raise ValueError(
                        f"This world model's flow starts from the ego's odometry (decoder.odometry=True): the context "
                        f"needs {key!r} [*batch, T, 1] = {(*batch, pixels.shape[-4], 1)} beside 'pixels', one value per "
                        f"frame (m/s, rad; the real env's observation has them); got "
                        f"{None if value is None else tuple(value.shape)}.")
        if self._ego_forecast[0] is not None and keys.COMMAND not in context.keys():
            raise ValueError("This world model forecasts the ego's controls from its command "
                             "(decoder.odometry_controls='predicted'): the context needs 'command' [*batch] or "
                             f"[*batch, T] (the high-level command index) beside 'pixels'; it holds "
                             f"{sorted(map(str, context.keys(True, True)))}.")
        return pixels

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDict:
        given = tensordict is not None and not tensordict.is_empty()
        if given and keys.PIXELS in tensordict.keys():
            context = tensordict
        else:  # torchrl resets with an empty (or done-only) tensordict: use the default context
            context = self._context if self._context is not None else (tensordict if given else None)
        if context is None:
            raise ValueError(
                "PFPWorldModelEnv.reset needs a context: env.reset(TensorDict(pixels=[*, T, 3, H, W], "
                "batch_size=[*])) or a default one via PFPWorldModelEnv(model, context=...) / set_context()."
            )
        context = _as_context(context)
        past = self.io.data.past_frames
        pixels = self._check_context(context)[..., -past:, :, :, :]
        lead = pixels.shape[:-4]
        td = TensorDict({keys.PIXELS: pixels.to(self.device)}, batch_size=lead, device=self.device)
        if keys.LATENT in context.keys():
            td.set(keys.LATENT, context.get(keys.LATENT).to(self.device))
        prior = self._checked_prior(context, lead) if self.residual_actions else None
        td = self._encoder(td)
        z_t = td.get(keys.DYNAMICS)[..., self.io.data.present_index, :, :, :]
        out = TensorDict(
            {keys.HIDDEN: self._predictor.initial_state(z_t), keys.LATENT: td.get(keys.LATENT)},
            batch_size=lead, device=self.device,
        )
        zeros = self.observation_spec.zero(lead)
        out.update(zeros.exclude(keys.HIDDEN, keys.LATENT))
        if self._anchoring[0] is not None:
            odometry = ([context.get(key)[..., -past:, :].to(self.device) for key in (keys.SPEED, keys.STEERING)]
                        if self.io.odometry else [])
            forecast = self._ego_forecast[0] is not None
            anchor = self._anchoring[0].anchor(td.get(keys.PIXELS), *odometry,
                                               with_odometry=self.kinematics is None and not forecast,
                                               with_vehicles=self.tracks_vehicles)
            anchor.update(step=torch.zeros(*lead, 1, dtype=torch.int64, device=self.device))
            if forecast:
                anchor.update(ego_flows=self._ego_flows(td, context, odometry))
            for name, value in anchor.items():
                out.set((keys.ANCHOR, name), value)
            if self.kinematics is not None:
                out.set(keys.ANCHOR_SPEED, odometry[0][..., -1, :])
        if prior is not None:
            out.set(keys.PRIOR_ACTION, prior)
        out.update(self.full_done_spec.zero(lead))
        return out

    def _ego_flows(self, td: TensorDictBase, context: TensorDictBase, odometry: list[torch.Tensor]) -> torch.Tensor:
        """The odometry's flow of each frame of the ego's forecast controls, [*, N_f, 2, H, W]."""
        command = context.get(keys.COMMAND).to(self.device)
        if command.ndim > td.batch_dims:  # one per frame: the present's is the last
            command = command[..., -1]
        forecast = self._ego_forecast[0](td.clone(recurse=False).update(
            {keys.COMMAND: command, keys.SPEED: odometry[0], keys.STEERING: odometry[1]}))
        return self._anchoring[0].ego_flows(forecast.get(keys.EGO_SPEED), forecast.get(keys.EGO_STEERING))

    def _checked_prior(self, context: TensorDictBase, lead: torch.Size) -> torch.Tensor:
        a = self.io.action_dim
        prior = context.get(keys.PRIOR_ACTION, None)
        if prior is None or tuple(prior.shape) != (*lead, a):
            raise ValueError(f"This world model plans residual actions (residual_actions=True): its context needs "
                             f"'prior_action' [*batch, {a}] = {(*lead, a)} in [-1, 1], the action the residuals start "
                             f"from; got {None if prior is None else tuple(prior.shape)}.")
        return prior.to(self.device).clamp(-1.0, 1.0)

    def _step(self, tensordict: TensorDictBase) -> TensorDict:
        if not self.action_conditioned:
            return super()._step(tensordict)
        action = self._checked_action(tensordict)
        executed, cost = self._executed(tensordict, action)
        out = super()._step(tensordict.clone(recurse=False).set(keys.ACTION, executed))
        return out if cost is None else out.set(keys.REWARD, out.get(keys.REWARD) - cost)

    def _executed(self, tensordict: TensorDictBase, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The action the world model executes and, for residual actions, the residual's cost [*, 1]."""
        if not self.residual_actions:
            return action, None
        executed = (tensordict.get(keys.PRIOR_ACTION) + action).clamp(-1.0, 1.0)
        return executed, (self.residual_cost.to(action.dtype) * action.pow(2)).sum(-1, keepdim=True)

    @torch.no_grad()
    def plan_return(self, state: TensorDictBase, actions: torch.Tensor) -> torch.Tensor:
        """The imagined return of fixed action sequences from ``state`` (a :meth:`reset` output), scored as
        torchrl's planners score a candidate (no reward after an imagined crash), without the env's per-step
        bookkeeping: to compare a few plans quickly.

        Shapes:
            state [*], actions [*, H, A] (clipped to [-1, 1]) -> return [*, 1]
        """
        td = state.clone()  # the world model writes each next state into td, nested entries included
        total = torch.zeros(*state.batch_size, 1, device=self.device)
        alive = torch.ones_like(total, dtype=torch.bool)
        for i in range(actions.shape[-2]):
            executed, cost = self._executed(td, actions[..., i, :].to(self.device).clamp(-1.0, 1.0))
            td = self.world_model(td.set(keys.ACTION, executed))  # writes the next state into td
            reward = td.get(keys.REWARD) if cost is None else td.get(keys.REWARD) - cost
            total = total + reward * alive
            alive = alive & ~td.get(keys.DONE)
        return total

    def _checked_action(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The action [*batch, A], clipped to [-1, 1] as highway-env's ContinuousAction clips it; NaN, inf
        or a shape that does not match the batch are refused."""
        a = self.io.action_dim
        if keys.ACTION not in tensordict.keys():
            raise ValueError(f"PFPWorldModelEnv.step needs 'action' [*batch, {a}] (acceleration, steering in [-1, 1]).")
        action = tensordict.get(keys.ACTION)
        expected = (*tensordict.batch_size, a)
        if tuple(action.shape) != expected:
            raise ValueError(f"'action' must be [*batch, {a}] = {list(expected)} for this batch, got "
                             f"{list(action.shape)}; give one action per imagined rollout.")
        if not bool(torch.isfinite(action).all()):
            raise ValueError(f"'action' holds NaN or inf ({int((~torch.isfinite(action)).sum())} of {action.numel()} "
                             "values); a planner or policy upstream produced them.")
        return action.clamp(-1.0, 1.0)

    def _continue_ended(self, tensordict: TensorDictBase) -> TensorDict:
        """The "reset" of imagined episodes that ended inside a rollout with ``break_when_any_done=False``
        (torchrl's planners run every candidate for the full horizon): there is no context to restart
        from, so each goes on imagining from where it ended; planners ignore rewards after a done."""
        out = tensordict.exclude(*self.reset_keys).clone(False)
        return out.update(self.full_done_spec.zero(tensordict.batch_size))

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            torch.manual_seed(seed)

    def reset(self, tensordict: TensorDictBase | Mapping | None = None, **kwargs) -> TensorDictBase:
        """Reset from ``tensordict`` (a context, see the module docstring) or the default context."""
        if kwargs.get("select_reset_only") and isinstance(tensordict, TensorDictBase) and keys.HIDDEN in tensordict.keys():
            return self._continue_ended(tensordict)  # torchrl's maybe_reset inside a rollout
        return super().reset(_as_context(tensordict), **kwargs)


class _DoneFromTerminated(TensorDictModuleBase):
    """``done`` = ``terminated``: imagined episodes end only by a predicted collision."""

    in_keys = [keys.TERMINATED]
    out_keys = [keys.DONE]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.set(keys.DONE, tensordict.get(keys.TERMINATED).clone())


__all__ = ["PFPWorldModelEnv"]
