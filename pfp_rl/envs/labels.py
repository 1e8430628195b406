"""The camera's labels without highway-env: its classes, and the rays of its depth label.

Our depth stand-in (:func:`free_space_depth`) casts rays from the ego's centre and stops each at the first
off-road, vehicle or obstacle pixel; every pixel of a bearing gets that bearing's stopping range. This
module holds the geometry (which bearing each pixel lies on, how far it is from the ego) and the cast,
with no highway-env import, so the labels (:class:`~pfp_rl.envs.bev.BEVRasteriser`) and the model's
depth from its own segmentation (:class:`~pfp_rl.models.ray_depth.RayCastDepth`) share one definition.

Examples:
    >>> import numpy as np
    >>> rays = view_rays((8, 8), metres_per_pixel=1.0)
    >>> rays.range_m.shape, rays.bins.shape, rays.border.shape
    ((64,), (64,), (25,))
    >>> depth, visible = free_space_depth(np.full(64, ROAD), rays)  # nothing blocks: the border
    >>> bool((depth == rays.border[rays.bins]).all()), bool(visible.all())
    (True, True)
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["CLASSES", "BLOCKING_CLASSES", "EGO_ROW", "ViewRays", "ego_offsets", "view_rays", "free_space_depth"]

CLASSES: tuple[str, ...] = ("off_road", "road", "lane_marking", "vehicle", "ego", "obstacle")
OFF_ROAD, ROAD, LANE_MARKING, VEHICLE, EGO, OBSTACLE = range(len(CLASSES))
BLOCKING_CLASSES: tuple[int, ...] = (OFF_ROAD, VEHICLE, OBSTACLE)
"""The classes that stop a depth ray."""

EGO_ROW = 0.75
"""Where the ego's centre sits in the view, as a fraction of H from the top (:class:`~pfp_rl.envs.bev.BEVSpec`)."""


@dataclass(frozen=True)
class ViewRays:
    """Per pixel (flat, row-major): ``range_m`` [H*W] metres from the ego, ``bins`` [H*W] its bearing bin;
    per bin: ``border`` [n_bins], the farthest range of the view along it."""

    range_m: np.ndarray
    bins: np.ndarray
    border: np.ndarray

    @property
    def n_bins(self) -> int:
        return len(self.border)


def ego_offsets(image_size: tuple[int, int], metres_per_pixel: float, ego_row: float = EGO_ROW
                ) -> tuple[np.ndarray, np.ndarray]:
    """Forward and right offsets (metres) of every pixel centre from the ego. Shapes: [H*W] each."""
    h, w = image_size
    r0, c0 = h * ego_row - 0.5, w / 2 - 0.5
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    return ((r0 - rows) * metres_per_pixel).ravel(), ((cols - c0) * metres_per_pixel).ravel()


def view_rays(image_size: tuple[int, int], metres_per_pixel: float, ego_row: float = EGO_ROW) -> ViewRays:
    """The depth label's rays: one bearing bin per about one pixel of arc at the view's border."""
    forward, right = ego_offsets(image_size, metres_per_pixel, ego_row)
    range_m = np.hypot(forward, right)
    n_bins = max(16, int(2 * math.pi * max(image_size) / 2))
    bins = ((np.arctan2(right, forward) + math.pi) / (2 * math.pi) * n_bins).astype(np.int64) % n_bins
    border = np.zeros(n_bins)
    np.maximum.at(border, bins, range_m)
    return ViewRays(range_m=range_m, bins=bins, border=border)


def free_space_depth(seg: np.ndarray, rays: ViewRays) -> tuple[np.ndarray, np.ndarray]:
    """Depth stand-in: free-space range from the ego along each pixel's bearing.

    In a top view every pixel is a point on the ground, so the distance from the ego to the pixel
    is the same picture in every frame (useless as a label). A camera's depth is the distance to
    the first surface along a ray; our analogue casts rays from the ego and stops them at the first
    blocking pixel (another vehicle, an obstacle, off-road). Each pixel gets the stopping range of its
    bearing (the view's border if nothing is hit), and is *visible* when it lies on or before that stop:
    the model must learn where free space ends, the BEV analogue of geometry.

    Shapes: seg [H*W] class indices -> depth [H*W] (metres), visible [H*W] bool.
    """
    blocking = np.isin(seg, BLOCKING_CLASSES)
    hit = rays.border.copy()
    np.minimum.at(hit, rays.bins[blocking], rays.range_m[blocking])
    depth = hit[rays.bins]
    return depth, rays.range_m <= depth + 1e-6
