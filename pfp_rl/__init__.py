"""pfp_rl: probabilistic future prediction for driving (Hu et al., ECCV 2020) in TorchRL.

The public API is listed in ``__all__``; names are imported on first use, so ``import pfp_rl``
stays light (highway-env and matplotlib load only when a name that needs them is used).
"""
from __future__ import annotations

from pfp_rl.lazy import lazy_exports

__version__ = "0.1.0"

_EXPORTS: dict[str, str] = {
    # configuration and network
    "PFPConfig": "pfp_rl.config.pfp_config",
    "build_model": "pfp_rl.models.pfp_model",
    "PFPModel": "pfp_rl.models.pfp_model",
    "compile_model": "pfp_rl.training.compile",
    # losses and metrics
    "PFPLoss": "pfp_rl.objectives.pfp_loss",
    "ConditionalImitationLoss": "pfp_rl.objectives.imitation_loss",
    "metrics": "pfp_rl.evaluation.metrics",
    # driving world and data
    "make_highway_env": "pfp_rl.envs.highway",
    "collect_expert_data": "pfp_rl.data.dataset",
    "load_expert_data": "pfp_rl.data.dataset",
    "SequenceSampler": "pfp_rl.data.sampling",
    # imagination, planning and driving
    "PFPWorldModelEnv": "pfp_rl.envs.world_model",
    "SceneReward": "pfp_rl.envs.scene_reward",
    "ImitationPolicy": "pfp_rl.policies.imitation_policy",
    "PlanningPolicy": "pfp_rl.policies.planning_policy",
    # training, evaluation, pictures
    "train": "pfp_rl.training.loop",
    "load_model": "pfp_rl.training.checkpoint",
    "evaluate_checkpoint": "pfp_rl.evaluation.evaluate",
    "visualize": "pfp_rl.evaluation.pictures",
}

__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, modules=("metrics",))
