"""Bird's-eye rasteriser: road geometry, ego placement, depth and flow labels."""
from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from pfp_rl.envs.bev import (
    CLASSES, EGO, LANE_MARKING, ROAD, VEHICLE, BEVRasteriser, BEVSpec, flow_to_next,
    warp_segmentation,
)
from pfp_rl.envs.scenarios import SCENARIOS, DrivingSession, make_gym_env

warnings.filterwarnings("ignore", category=DeprecationWarning)


def _session(scenario: str, size: int = 64, seed: int = 0) -> DrivingSession:
    spec = BEVSpec((size, size), SCENARIOS[scenario].metres_per_pixel)
    session = DrivingSession(scenario, spec, frame_rate=5, expert=True)
    session.reset(seed)
    return session


def test_classes_contract():
    assert CLASSES == ("off_road", "road", "lane_marking", "vehicle", "ego", "obstacle")


@pytest.mark.parametrize("scenario", ["roundabout", "intersection", "highway"])
def test_road_pixels_agree_with_lane_on_lane(scenario):
    env = make_gym_env(scenario)
    env.reset(seed=1)
    u = env.unwrapped
    spec = BEVSpec((64, 64), SCENARIOS[scenario].metres_per_pixel)
    bev = BEVRasteriser(u.road, spec, noise_std=0)
    seg = bev.road_classes(bev.world_points(u.vehicle.position, u.vehicle.heading))
    points = bev.world_points(u.vehicle.position, u.vehicle.heading)
    rng = np.random.default_rng(0)
    pick = rng.choice(len(points), 400, replace=False)
    pick = pick[seg[pick] != LANE_MARKING]  # painted lines straddle the road edge
    lanes = [lane for a in u.road.network.graph.values() for b in a.values() for lane in b]

    def on_road(p):
        for lane in lanes:
            s, r = lane.local_coordinates(p)
            if lane.on_lane(p, s, r) and 0 <= s <= lane.length:
                return True
        return False

    truth = np.array([on_road(points[i]) for i in pick])
    agree = np.mean(truth == (seg[pick] == ROAD))
    assert truth.any() and (~truth).any(), "the sample should hold both road and off-road"
    assert agree >= 0.99, agree


def test_ego_at_configured_place_pointing_up_on_roundabout():
    spec = BEVSpec((48, 48), 0.75, ego_row=0.7)
    session = DrivingSession("roundabout", spec, frame_rate=5, expert=True, command="left")
    session.reset(0)
    headings = []
    for _ in range(30):
        frame = session.frame
        rows, cols = np.nonzero(frame.segmentation == EGO)
        r0, c0 = spec.ego_pixel
        assert abs(rows.mean() - r0) < 0.6 and abs(cols.mean() - c0) < 0.6
        assert np.ptp(rows) > np.ptp(cols), "the ego's long side must be vertical"
        ahead = frame.ego_position + 10 * np.array([math.cos(frame.ego_heading), math.sin(frame.ego_heading)])
        col, row = spec.world_to_pixel(ahead[None], frame.ego_position, frame.ego_heading)[0]
        assert abs(col - c0) < 1e-6 and row == pytest.approx(r0 - 10 / 0.75)
        headings.append(frame.ego_heading)
        session.step(None)
    assert np.ptp(np.unwrap(headings)) > 0.8, "the test must cover a range of headings"


def _warp_accuracy(scenario: str, frames: int = 8, zero: bool = False, only=None) -> tuple[int, int]:
    session = _session(scenario)
    hits = total = 0
    for _ in range(frames):
        frame = session.frame
        past, *_ = session.step(None)
        valid = past["flow_valid"] if only is None else past["flow_valid"] & (frame.segmentation == only)[None]
        flow = 0 * past["flow"] if zero else past["flow"]
        idx, labels = warp_segmentation(frame.segmentation, flow, valid)
        hits += int((session.frame.segmentation.ravel()[idx] == labels).sum())
        total += len(idx)
    return hits, total


@pytest.mark.parametrize("scenario", list(SCENARIOS))
def test_warping_with_flow_reproduces_next_segmentation(scenario):
    hits, total = _warp_accuracy(scenario)
    assert total > 1000 and hits / total >= 0.95, hits / total


@pytest.mark.parametrize("scenario", ["intersection", "roundabout"])
def test_zero_flow_does_worse_on_moving_traffic(scenario):
    """Traffic that moves relative to the ego (crossing, turning) is where flow matters."""
    hits, total = _warp_accuracy(scenario, frames=12, only=VEHICLE)
    zero_hits, _ = _warp_accuracy(scenario, frames=12, zero=True, only=VEHICLE)
    assert total > 50, "traffic must be in view"
    assert hits / total >= zero_hits / total + 0.1, (hits / total, zero_hits / total)


def test_flow_invalid_for_vehicle_that_leaves():
    session = _session("intersection", size=64)
    for _ in range(30):  # until another vehicle is in view
        frame = session.frame
        others = [u for u in np.unique(frame.instance) if (frame.segmentation[frame.instance == u] == VEHICLE).any()]
        if others:
            break
        session.step(None)
    assert others, "seed 0 should show another vehicle within 6 s"
    session.step(None)
    gone = session.frame
    gone.poses = {k: v for k, v in gone.poses.items() if k != others[0]}
    flow, valid = flow_to_next(frame, gone, session.spec)
    assert not valid[0][frame.instance == others[0]].any()
    assert valid[0][frame.instance == -1].all()
    assert flow.shape == (2, 64, 64) and flow.dtype == np.float32


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(image_size=(4, 4)), r"image_size must be \(H, W\).*got \(4, 4\)"),
        (dict(image_size=(64,)), r"image_size must be"),
        (dict(metres_per_pixel=0.0), r"metres_per_pixel must be .* got 0.0"),
        (dict(ego_row=0.3), r"ego_row must be in \[0.5, 1\), got 0.3"),
    ],
)
def test_spec_rejects_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        BEVSpec(**kwargs)


def test_pixels_are_not_the_label_palette():
    session = _session("highway", size=32)
    frame = session.frame
    assert frame.pixels.dtype == np.uint8 and frame.pixels.shape == (3, 32, 32)
    road = frame.segmentation == ROAD
    assert frame.pixels[:, road].std() > 1.0, "mild noise on the road"
    assert not np.array_equal(frame.pixels[0], frame.segmentation.astype(np.uint8))
