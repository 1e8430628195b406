"""The reward of imagined futures: collision risk, off-road mass and progress, read off one predicted frame
on a ring of pixels around the ego."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import nn

from pfp_rl.envs.bev import CLASSES, EGO, OBSTACLE, OFF_ROAD, VEHICLE, BEVSpec

# highway-env's Vehicle.LENGTH / WIDTH, metres.
EGO_LENGTH, EGO_WIDTH = 5.0, 2.0


def ego_ring_mask(spec: BEVSpec, *, length: float = EGO_LENGTH, width: float = EGO_WIDTH,
                  margin: tuple[float, float] = (1.5, 0.5)) -> torch.Tensor:
    """Pixels of a ring around the ego's rectangle in the ego-centred view. Shape: [H, W] bool.

    The rasteriser paints the ego on top of everything, so the ego's own pixels are always "ego":
    a vehicle touching it shows up in the ring just outside (``margin`` = (longitudinal, lateral)
    metres). That ring is where :class:`SceneReward` measures collision risk and off-road mass.
    """
    forward, right = (torch.as_tensor(x, dtype=torch.float32) for x in spec.ego_grid())
    inside = (forward.abs() <= length / 2) & (right.abs() <= width / 2)
    zone = (forward.abs() <= length / 2 + margin[0]) & (right.abs() <= width / 2 + margin[1])
    ring = (zone & ~inside).reshape(spec.image_size)
    if not ring.any():
        raise ValueError(
            f"The ego ring is empty at {spec.metres_per_pixel} m/px and margin {margin}; use a larger "
            "margin or a finer view (smaller metres_per_pixel)."
        )
    return ring


@dataclass(frozen=True)
class RewardWeights:
    """The weights of :class:`SceneReward`'s terms, per imagined step.

    Attributes:
        progress: per metre the ego advances in one frame.
        collision: per unit of collision risk (the ring's mean p(vehicle) + p(obstacle), in [0, 1]).
        off_road: per unit of off-road mass on the ring (in [0, 1]).
        collision_threshold: collision risk above which the step is a predicted crash (terminated).
        crash_penalty: paid once when an imagined episode ends in a crash: 10 steps at full collision
            risk by default, more than any N_f-step near miss (see :class:`SceneReward`).
    """

    progress: float = 0.1
    collision: float = 10.0
    off_road: float = 2.0
    collision_threshold: float = 0.5
    crash_penalty: float = 100.0

    def __post_init__(self) -> None:
        negative = {k: v for k, v in dataclasses.asdict(self).items() if k != "collision_threshold" and v < 0}
        if negative:
            raise ValueError(f"reward weights must be >= 0, got {negative}.")
        if not 0 < self.collision_threshold < 1:
            raise ValueError(f"collision_threshold must be in (0, 1) (a collision risk), got {self.collision_threshold}.")


class SceneReward(nn.Module):
    """Reward and termination from one predicted frame.

    With p the per-pixel class probabilities (softmax of the segmentation logits) and R the ring
    around the ego (:func:`ego_ring_mask`):

    * ``collision_risk`` = mean over R of p(vehicle) + p(obstacle), in [0, 1];
    * ``off_road`` = mean over R of p(off_road), in [0, 1];
    * ``progress`` = metres the ego advances in one frame, read off the predicted flow: static world
      points (road, markings, off-road) move down the ego view (+row) by the ego's displacement, so
      progress = metres_per_pixel * sum_px p_static * flow_row / sum_px p_static (0 without flow);
    * ``reward = w.progress * progress - w.collision * collision_risk - w.off_road * off_road
      - w.crash_penalty * terminated`` with ``w`` the :class:`RewardWeights`;
    * ``terminated`` (a predicted collision) when collision_risk > ``w.collision_threshold``.

    The crash penalty is there because planners ignore the rewards after an imagined episode ends
    (torchrl's ``_mask_post_done_reward``): without it, crashing at once would cost one step of
    collision risk and look cheaper than driving on near another car. Its default, 10 steps at full
    collision risk, outweighs any N_f-step near miss.

    Args:
        ring: [H, W] bool pixels where risk is measured (:func:`ego_ring_mask`).
        metres_per_pixel: view scale, turning flow (pixels) into metres.

    Shapes:
        segmentation logits [*, K, H, W], flow [*, 2, H, W] or None -> reward, terminated (bool),
        collision_risk, off_road, progress: each [*, 1]
    """

    def __init__(self, ring: torch.Tensor, *, metres_per_pixel: float = 1.0,
                 weights: RewardWeights = RewardWeights()) -> None:
        super().__init__()
        if ring.dtype != torch.bool or ring.ndim != 2 or not ring.any():
            raise ValueError(f"ring must be a non-empty [H, W] bool mask, got {ring.dtype} of shape {tuple(ring.shape)}.")
        if not isinstance(weights, RewardWeights):
            raise TypeError(f"weights must be a RewardWeights, got {type(weights).__name__}.")
        self.register_buffer("ring_index", ring.flatten().nonzero().squeeze(-1), persistent=False)
        self.image_size = tuple(ring.shape)
        self.metres_per_pixel = metres_per_pixel
        self.weights = weights

    @classmethod
    def from_bev_spec(cls, spec: BEVSpec, **kwargs) -> SceneReward:
        """The reward of a view rendered with ``spec`` (its ego pixel and scale)."""
        margin = kwargs.pop("margin", (1.5, 0.5))
        return cls(ego_ring_mask(spec, margin=margin), metres_per_pixel=spec.metres_per_pixel, **kwargs)

    def forward(self, segmentation: torch.Tensor, flow: torch.Tensor | None = None) -> tuple[torch.Tensor, ...]:
        if tuple(segmentation.shape[-2:]) != self.image_size or segmentation.shape[-3] != len(CLASSES):
            raise ValueError(
                f"SceneReward expects segmentation logits [*, {len(CLASSES)}, {self.image_size[0]}, "
                f"{self.image_size[1]}], got {tuple(segmentation.shape)}; build it for the model's image size."
            )
        ring = segmentation.flatten(-2).index_select(-1, self.ring_index).softmax(dim=-2)  # [*, K, n]
        collision = (ring[..., VEHICLE, :] + ring[..., OBSTACLE, :]).mean(-1, keepdim=True)
        off_road = ring[..., OFF_ROAD, :].mean(-1, keepdim=True)
        if flow is None:
            progress = torch.zeros_like(collision)
        else:
            probs = segmentation.softmax(dim=-3)
            static = 1.0 - probs[..., VEHICLE, :, :] - probs[..., EGO, :, :] - probs[..., OBSTACLE, :, :]
            moved = (static * flow[..., 1, :, :]).sum((-1, -2)) / static.sum((-1, -2)).clamp_min(1e-6)
            progress = self.metres_per_pixel * moved.unsqueeze(-1)
        crashed = collision > self.weights.collision_threshold
        w = self.weights
        reward = (w.progress * progress - w.collision * collision - w.off_road * off_road
                  - w.crash_penalty * crashed.to(collision.dtype))
        return reward, crashed, collision, off_road, progress


__all__ = ["EGO_LENGTH", "EGO_WIDTH", "RewardWeights", "SceneReward", "ego_ring_mask"]
