"""Other vehicles moved at the velocity they were seen moving: a weight-free tracker (our departure, issue 11).

Backward warping reads the flow at the target pixel, so it moves the static scene but not a car: the pixels a
car drives onto belong to the road, whose flow is the ego's. Our present path therefore moves every other
car with the static scene, and its vehicle IoU falls to Repeat frame's by +1 s. :class:`VehicleMotion` moves
each car on its own, at constant velocity:

1. the present frame's vehicle pixels (the argmax of the single-frame heads) are split into 8-connected
   components (:func:`connected_components`);
2. the previous frame's vehicle probability is moved into the present view as if it were static (backward
   warp along the odometry's flow of the controls applied from t-1 to t);
3. a component's velocity relative to the static scene is the shift within ``radius`` pixels that overlaps it
   best with (2), refined to sub-pixel by a parabola through the neighbouring shifts
   (:func:`component_velocities`); one that overlaps nothing by ``min_overlap`` of its area (a car entering the
   view) stays with the scene;
4. in future frame t+i each moving component is carried by the scene's displacement plus i times its
   velocity (:meth:`VehicleMotion.move`): the pixels it leaves lose the vehicle class, the pixels it covers
   take it, and their flow gains its velocity.

The velocity is in the view's pixels: a turning ego does not rotate it.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from pfp_rl.models.warp import backward_warp

__all__ = ["VehicleMotion", "component_velocities", "connected_components"]


def connected_components(mask: torch.Tensor, max_components: int) -> torch.Tensor:
    """The ``max_components`` largest 8-connected components of each mask, one channel each, largest first.

    Shapes:
        mask [B, H, W] (bool) -> [B, max_components, H, W] (0/1, the dtype float32; channels past a mask's last
        component are zeros)

    Examples:
        >>> mask = torch.zeros(1, 4, 5, dtype=torch.bool); mask[0, 0, :2] = True; mask[0, 2:, 4] = True
        >>> mask[0, 3, 3] = True  # touches (2, 4) diagonally: one component of 3 pixels
        >>> connected_components(mask, 3).sum((-2, -1)).tolist()
        [[3.0, 2.0, 0.0]]
    """
    if mask.ndim != 3 or mask.dtype != torch.bool:
        raise ValueError(f"connected_components takes a bool mask [B, H, W], got {mask.dtype} {tuple(mask.shape)}.")
    b, h, w = mask.shape
    index = torch.arange(1, h * w + 1, dtype=torch.float32, device=mask.device).reshape(1, h, w)
    labels = torch.where(mask, index, torch.zeros(()))
    while True:  # every pixel takes the largest label of its 3x3 neighbourhood inside the mask
        grown = F.max_pool2d(labels[:, None], 3, stride=1, padding=1)[:, 0] * mask
        if torch.equal(grown, labels):
            break
        labels = grown
    out = torch.zeros(b, max_components, h, w, device=mask.device)
    for i in range(b):
        ids, counts = labels[i][mask[i]].unique(return_counts=True)
        largest = ids[counts.argsort(descending=True, stable=True)[:max_components]]
        out[i, : largest.numel()] = (labels[i][None] == largest[:, None, None]).float()
    return out


def component_velocities(components: torch.Tensor, previous: torch.Tensor, *, radius: int,
                         min_overlap: float) -> torch.Tensor:
    """Each component's shift from ``previous`` in pixels per frame, (x, y).

    The shift s maximises the share of the component's pixels p with ``previous[p - s]`` (the car at p was at
    p - s a frame ago), less 1e-3 per pixel of |s|_1 so that ties go to the smallest shift; the parabola through
    the scores of its neighbours on each axis refines it. A component whose best share is below
    ``min_overlap`` (or an empty channel) gets 0.

    Shapes:
        components [B, N, H, W] in {0, 1}, previous [B, 1, H, W] in [0, 1] -> [B, N, 2]

    Examples:
        >>> previous = torch.zeros(1, 1, 8, 8); previous[..., 3, 2:4] = 1.0
        >>> car = torch.zeros(1, 1, 8, 8); car[..., 3, 4:6] = 1.0  # two pixels to the right
        >>> component_velocities(car, previous, radius=3, min_overlap=0.5).tolist()
        [[[2.0, 0.0]]]
    """
    if radius < 1:
        raise ValueError(f"radius is the largest shift searched, in pixels per frame, >= 1; got {radius}.")
    h, w = components.shape[-2:]
    side = 2 * radius + 1
    used = components.flatten(-2).amax(-1).amax(0) > 0  # [N]: the channels some mask of the batch fills
    if not bool(used.all()):
        velocity = torch.zeros(*components.shape[:-2], 2, dtype=components.dtype, device=components.device)
        if bool(used.any()):
            velocity[:, used] = component_velocities(components[:, used], previous, radius=radius,
                                                     min_overlap=min_overlap)
        return velocity
    padded = F.pad(previous, (radius,) * 4)
    area = components.sum((-2, -1)).clamp_min(1.0)
    scores = torch.stack([(components * padded[..., radius - dy : radius - dy + h, radius - dx : radius - dx + w])
                          .sum((-2, -1)) / area
                          for dy in range(-radius, radius + 1) for dx in range(-radius, radius + 1)], dim=-1)
    shifts = torch.arange(-radius, radius + 1, dtype=scores.dtype, device=scores.device)
    size = shifts.abs()[:, None] + shifts.abs()[None, :]  # [dy, dx]
    best = (scores - 1e-3 * size.flatten()).argmax(-1)  # [B, N]
    grid = scores.unflatten(-1, (side, side))  # [B, N, dy, dx]
    row, col = best // side, best % side
    velocity = torch.stack([shifts[col] + _parabola(grid, row, col, axis=-1),
                            shifts[row] + _parabola(grid, row, col, axis=-2)], dim=-1)
    matched = scores.gather(-1, best[..., None])[..., 0] >= min_overlap
    return velocity * matched[..., None]


def _parabola(grid: torch.Tensor, row: torch.Tensor, col: torch.Tensor, *, axis: int) -> torch.Tensor:
    """The vertex of the parabola through the best score and its two neighbours along ``axis`` of ``grid``
    [B, N, side, side], in [-0.5, 0.5]; 0 at the window's edge or where the scores do not peak there."""
    side = grid.shape[-1]
    at = col if axis == -1 else row
    inside = (at > 0) & (at < side - 1)

    def score(offset: int) -> torch.Tensor:
        r = row if axis == -1 else (row + offset).clamp(0, side - 1)
        c = (col + offset).clamp(0, side - 1) if axis == -1 else col
        return grid.flatten(-2).gather(-1, (r * side + c)[..., None])[..., 0]

    before, centre, after = score(-1), score(0), score(1)
    curvature = before - 2.0 * centre + after
    peaked = inside & (curvature < 0)
    vertex = 0.5 * (before - after) / torch.where(peaked, curvature, torch.ones_like(curvature))
    return torch.where(peaked, vertex.clamp(-0.5, 0.5), torch.zeros_like(vertex))


class VehicleMotion(nn.Module):
    """Constant-velocity motion of the other vehicles for the present path (the module docstring's steps).

    Args:
        vehicle_class: the class id of the other vehicles (``pfp_rl.envs.bev.VEHICLE``).
        radius: the largest velocity searched, pixels per frame (4 px is 15 m/s at 0.75 m/px and 5 Hz).
        min_overlap: the share of a component's pixels its best shift must cover in the previous frame.
        max_components: how many cars are tracked per frame, the largest first; the others move with the scene.
        margin: nats by which a moved car's vehicle logit tops the other classes' maximum.

    Holds no weights.
    """

    SUPPRESSION = 10.0
    """Nats below the other logits' maximum that the vehicle logit takes on the pixels a moving car leaves."""

    def __init__(self, *, vehicle_class: int, radius: int = 4, min_overlap: float = 0.5, max_components: int = 16,
                 margin: float = 4.0) -> None:
        super().__init__()
        self.vehicle_class, self.radius, self.min_overlap = vehicle_class, radius, min_overlap
        self.max_components, self.margin = max_components, margin

    @classmethod
    def for_view(cls, vehicle_class: int, *, top_speed: float, frame_rate: float, metres_per_pixel: float,
                 **options) -> "VehicleMotion":
        """A tracker whose search covers cars up to ``top_speed`` m/s against the scene, in a view of
        ``metres_per_pixel`` at ``frame_rate`` Hz (``decoder.vehicle_top_speed``).

        Examples:
            >>> VehicleMotion.for_view(3, top_speed=15.0, frame_rate=5, metres_per_pixel=0.75).radius
            4
        """
        radius = max(1, math.ceil(top_speed / frame_rate / metres_per_pixel - 1e-6))
        return cls(vehicle_class=vehicle_class, radius=radius, **options)

    @torch.no_grad()
    def track(self, present_logits: torch.Tensor, previous_logits: torch.Tensor,
              scene_flow: torch.Tensor) -> dict[str, torch.Tensor]:
        """The present frame's cars and their velocities relative to the static scene.

        ``scene_flow`` is the static scene's flow from frame t-1 to t (the odometry's). Returns ``vehicles``
        [B, N, H, W] (0/1 components) and ``vehicle_velocity`` [B, N, 2] (pixels per frame, x then y).

        Shapes:
            present_logits, previous_logits [B, K, H, W], scene_flow [B, 2, H, W]
        """
        v = self.vehicle_class
        components = connected_components(present_logits.argmax(-3) == v, self.max_components)
        previous = backward_warp(previous_logits.softmax(-3)[:, v : v + 1], scene_flow)
        velocity = component_velocities(components, previous, radius=self.radius, min_overlap=self.min_overlap)
        return {"vehicles": components, "vehicle_velocity": velocity}

    def move(self, logits: torch.Tensor, flow: torch.Tensor, displacement: torch.Tensor,
             previous_displacement: torch.Tensor, vehicles: torch.Tensor, vehicle_velocity: torch.Tensor,
             horizon: torch.Tensor | int) -> tuple[torch.Tensor, torch.Tensor]:
        """Future frame t+``horizon``'s logits and flow with the tracked cars moved.

        ``displacement`` is the static scene's from the present to this frame (the present path's composed
        one), ``previous_displacement`` to the frame before (zeros for t+1), ``flow`` this frame's step flow. A
        car's pixels move by the displacement plus ``horizon`` times the car's velocity. A frame's flow label
        lies on the previous frame's pixels (``pfp_rl.data.sampling.flows_into_frames``), so the velocity is
        added to the flow where the car was in the frame before.

        Shapes:
            logits [B, K, H, W], flow, displacement, previous_displacement [B, 2, H, W], vehicles [B, N, H, W],
            vehicle_velocity [B, N, 2], horizon int or [B, 1] -> (logits [B, K, H, W], flow [B, 2, H, W])
        """
        horizon = torch.as_tensor(horizon, dtype=displacement.dtype, device=displacement.device).reshape(-1, 1, 1)
        moving = vehicle_velocity.abs().sum(-1) > 0  # [B, N]
        active = moving.any(0)  # only the channels with a moving car somewhere in the batch are warped
        if not bool(active.any()):
            return logits, flow
        cars = (vehicles * moving.to(vehicles.dtype)[..., None, None])[:, active]
        vehicle_velocity = vehicle_velocity[:, active]
        carried = backward_warp(cars.sum(1, keepdim=True), displacement)  # where the cars would be if they stood still
        moved = self._carried(cars, displacement, horizon * vehicle_velocity)
        new = moved.sum(1, keepdim=True) > 0.5  # [B, 1, H, W]
        left = (carried > 0.5) & ~new
        v = self.vehicle_class
        others = torch.cat([logits[:, :v], logits[:, v + 1 :]], dim=1).amax(1, keepdim=True)
        vehicle = logits[:, v : v + 1]
        vehicle = torch.where(new, torch.maximum(vehicle, others + self.margin), vehicle)
        vehicle = torch.where(left, others - self.SUPPRESSION, vehicle)
        logits = torch.cat([logits[:, :v], vehicle, logits[:, v + 1 :]], dim=1)
        before = self._carried(cars, previous_displacement, (horizon - 1) * vehicle_velocity)
        covered = before.sum(1, keepdim=True)
        velocity = (before[:, :, None] * vehicle_velocity[..., None, None]).sum(1) / covered.clamp_min(1e-6)
        return logits, flow + velocity * (covered > 0.5)

    @staticmethod
    def _carried(cars: torch.Tensor, displacement: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
        """Each car moved by the scene's displacement plus its own offset: [B, N, H, W], [B, 2, H, W], offset
        [B, N, 2] -> [B, N, H, W]."""
        return backward_warp(cars[:, :, None], displacement[:, None] + offset[..., None, None])[:, :, 0]
