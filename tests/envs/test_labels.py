"""The camera's labels without highway-env: the classes and the depth label's rays."""
from __future__ import annotations

import math

import numpy as np

from pfp_rl.envs.bev import BEVSpec
from pfp_rl.envs.labels import BLOCKING_CLASSES, CLASSES, ROAD, VEHICLE, ego_offsets, free_space_depth, view_rays


def test_free_space_depth_stops_at_first_vehicle():
    spec = BEVSpec((32, 32), 1.0, ego_row=0.75)
    fwd, right = spec.ego_grid()
    seg = np.full(32 * 32, ROAD)
    block = (np.abs(right) < 2) & (fwd > 9.5) & (fwd < 12.5)
    seg[block] = VEHICLE
    depth, visible = free_space_depth(seg, view_rays(spec.image_size, spec.metres_per_pixel, spec.ego_row))
    ahead = (np.abs(np.arctan2(right, fwd)) < math.radians(3)) & (fwd > 2)
    assert np.allclose(depth[ahead], depth[ahead][0]) and 9.5 < depth[ahead][0] < 10.6
    assert not visible[ahead & (fwd > 12)].any() and visible[ahead & (fwd < 9)].all()
    behind = (np.abs(np.arctan2(right, -fwd)) < math.radians(3)) & (fwd < -1)
    assert visible[behind].all(), "nothing blocks the view backwards"


def test_the_rays_cover_every_pixel_and_reach_the_border():
    rays = view_rays((64, 64), metres_per_pixel=0.75)
    assert rays.n_bins == 201 and rays.bins.min() >= 0 and rays.bins.max() < rays.n_bins
    assert np.allclose(rays.border[rays.bins] >= rays.range_m, True)
    fwd, right = ego_offsets((64, 64), 0.75)
    spec_fwd, spec_right = BEVSpec((64, 64), 0.75).ego_grid()
    assert np.array_equal(fwd, spec_fwd) and np.array_equal(right, spec_right)
    assert [CLASSES[c] for c in BLOCKING_CLASSES] == ["off_road", "vehicle", "obstacle"]
