"""Driving policies as TensorDict modules that a ``torchrl.collectors.Collector`` runs on the real env, and
what trains them.

* :class:`ImitationPolicy` (``imitation_policy.py``): the model's control head turned into highway-env's
  continuous action (the mapping is ``actions.py``).
* :class:`PlanningPolicy` (``planning_policy.py``): torchrl's ``CEMPlanner`` or ``MPPIPlanner`` over
  :class:`~pfp_rl.envs.world_model.PFPWorldModelEnv`, re-planning at every step.
* ``history.py``: the frame history both keep across steps, from torchrl's ``"is_init"``.
* ``dagger.py``: DAgger take-overs, the policy driving and the expert labelling its states;
  ``imitation_training.py``: fine-tuning the control head alone on such data.

The names below are imported on first use.

Examples:
    >>> from torchrl.envs import InitTracker, TransformedEnv
    >>> from pfp_rl.envs import make_highway_env
    >>> from pfp_rl.models import build_model
    >>> from pfp_rl.policies import ImitationPolicy
    >>> env = TransformedEnv(make_highway_env("highway", image_size=(32, 32)), InitTracker())
    >>> policy = ImitationPolicy.for_env(build_model("debug"), env)
    >>> env.rollout(3, policy)["action"].shape
    torch.Size([3, 2])
"""
from __future__ import annotations

from pfp_rl.lazy import lazy_exports

_EXPORTS: dict[str, str] = {
    "ImitationPolicy": "pfp_rl.policies.imitation_policy",
    "PlanningPolicy": "pfp_rl.policies.planning_policy",
    "FrameHistory": "pfp_rl.policies.history",
    "with_init_tracker": "pfp_rl.policies.history",
    "ACCELERATION_RANGE": "pfp_rl.policies.actions",
    "STEERING_RANGE": "pfp_rl.policies.actions",
    "action_ranges": "pfp_rl.policies.actions",
    "controls_to_action": "pfp_rl.policies.actions",
    "p_control_constants": "pfp_rl.policies.actions",
    "DaggerSettings": "pfp_rl.policies.dagger",
    "collect_dagger_episode": "pfp_rl.policies.dagger",
    "fit_control_head": "pfp_rl.policies.imitation_training",
    "with_new_control_head": "pfp_rl.policies.imitation_training",
}

__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
