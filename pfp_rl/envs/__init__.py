"""The driving world: highway-env scenarios seen through an ego-centred bird's-eye camera, and the
world-model env that imagines them.

The names below are imported on first use, so ``import pfp_rl.envs`` (and every ``pfp_rl.envs.<module>``
import, which runs this file first) loads neither highway-env nor torchrl until a name needs them.

Examples:
    >>> from pfp_rl.envs import CLASSES, make_highway_env
    >>> env = make_highway_env("intersection", image_size=(32, 32), expert=True)
    >>> env.rollout(3)["labels", "segmentation"].shape
    torch.Size([3, 32, 32])
    >>> CLASSES[0]
    'off_road'
"""
from __future__ import annotations

from pfp_rl.lazy import lazy_exports

_EXPORTS: dict[str, str] = {
    # the real env: scenarios, the camera's classes, the expert's commands
    "make_highway_env": "pfp_rl.envs.highway",
    "frames_from_transitions": "pfp_rl.envs.highway",
    "HighwayBEVEnv": "pfp_rl.envs.highway",
    "driving_session": "pfp_rl.envs.highway",
    "SCENARIOS": "pfp_rl.envs.scenarios",
    "BEVSpec": "pfp_rl.envs.bev",
    "CLASSES": "pfp_rl.envs.bev",
    "COMMANDS": "pfp_rl.envs.expert",
    # the imagined env and its reward
    "PFPWorldModelEnv": "pfp_rl.envs.world_model",
    "SceneReward": "pfp_rl.envs.scene_reward",
    "RewardWeights": "pfp_rl.envs.scene_reward",
    "EgoKinematics": "pfp_rl.envs.ego_kinematics",
}

__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
