"""The other cars moved at their observed velocity (decoder.vehicle_motion): components, velocities, the move."""
from __future__ import annotations

import pytest
import torch

from pfp_rl import keys
from pfp_rl.config import PFPConfig
from pfp_rl.data.synthetic import random_batch
from pfp_rl.models import build_model
from pfp_rl.models.vehicle_motion import VehicleMotion, component_velocities, connected_components

VEHICLE, K = 1, 3  # class 0: road, 1: vehicle, 2: anything else


def _logits(*cars: tuple[int, slice], size: int = 12) -> torch.Tensor:
    """[1, K, size, size] logits: road everywhere, a vehicle on each (row, columns) of ``cars``."""
    logits = torch.zeros(1, K, size, size)
    logits[:, 0] = 5.0
    for row, cols in cars:
        logits[:, VEHICLE, row, cols] = 10.0
    return logits


def test_connected_components_are_8_connected_and_the_largest_come_first():
    mask = torch.zeros(2, 6, 6, dtype=torch.bool)
    mask[0, 0, 0:3] = True  # 3 pixels
    mask[0, 1, 3] = True  # diagonal to (0, 2): the same component, 4 pixels
    mask[0, 4:6, 4:6] = True  # 4 pixels, apart
    mask[0, 5, 0] = True  # 1 pixel
    components = connected_components(mask, 2)  # the single pixel is dropped
    assert components.shape == (2, 2, 6, 6)
    first, second = torch.zeros(6, 6), torch.zeros(6, 6)
    first[0, 0:3], first[1, 3] = 1.0, 1.0
    second[4:6, 4:6] = 1.0
    assert {tuple(c.flatten().tolist()) for c in components[0]} == {tuple(m.flatten().tolist()) for m in (first, second)}
    assert torch.equal(components[1], torch.zeros(2, 6, 6))  # an empty mask: empty channels
    with pytest.raises(ValueError, match=r"bool mask \[B, H, W\]"):
        connected_components(mask.float(), 2)


def test_component_velocities_find_the_shift_subpixel_and_leave_unmatched_cars_still():
    previous = torch.zeros(1, 1, 12, 12)
    previous[..., 3, 2:5] = 1.0  # a car, 3 px long
    previous[..., 8, 6:9] = 1.0  # a car that stands still
    cars = torch.zeros(1, 4, 12, 12)
    cars[0, 0, 4, 4:7] = 1.0  # the first car, 2 right and 1 down
    cars[0, 1, 8, 6:9] = 1.0
    cars[0, 2, 0, 10:12] = 1.0  # a car that was not there: entering the view
    half = torch.zeros(1, 1, 12, 12)
    half[..., 3, 2:5] = 0.5
    half[..., 3, 3:6] += 0.5  # the car half a pixel on: bilinear
    velocity = component_velocities(cars, previous, radius=3, min_overlap=0.5)
    torch.testing.assert_close(velocity[0, :3], torch.tensor([[2.0, 1.0], [0.0, 0.0], [0.0, 0.0]]))
    assert torch.equal(velocity[0, 3], torch.zeros(2))  # an empty channel
    car = torch.zeros(1, 1, 12, 12)
    car[..., 3, 4:7] = 1.0
    ahead = component_velocities(car, half, radius=3, min_overlap=0.5)[0, 0]  # 1.5 px on from the blurred car
    assert 1.25 <= ahead[0] <= 1.75 and ahead[1] == 0.0
    with pytest.raises(ValueError, match="radius is the largest shift"):
        component_velocities(cars, previous, radius=0, min_overlap=0.5)


def test_track_measures_the_velocity_against_the_static_scene():
    motion = VehicleMotion(vehicle_class=VEHICLE, radius=4)
    present, previous = _logits((5, slice(6, 9))), _logits((5, slice(4, 7)))  # 2 px right in the view
    still = motion.track(present, previous, torch.zeros(1, 2, 12, 12))
    torch.testing.assert_close(still["vehicle_velocity"][0, 0], torch.tensor([2.0, 0.0]))
    scene = torch.zeros(1, 2, 12, 12)
    scene[:, 0] = -1.0  # the ego drives right: the static scene moves 1 px left a frame
    driving = motion.track(present, previous, scene)
    torch.testing.assert_close(driving["vehicle_velocity"][0, 0], torch.tensor([3.0, 0.0]))  # 3 px on the ground
    assert driving["vehicles"][0, 0, 5, 6:9].tolist() == [1.0, 1.0, 1.0] and driving["vehicles"][0, 0].sum() == 3


def test_move_carries_a_car_by_its_velocity_and_frees_what_it_leaves():
    motion = VehicleMotion(vehicle_class=VEHICLE, margin=4.0)
    logits = _logits((5, slice(2, 4)))
    logits[:, 2, 5, 4:8] = 7.0  # ahead of the car the present is unsure: class 2 at 7 over road 5
    vehicles = torch.zeros(1, 2, 12, 12)
    vehicles[0, 0, 5, 2:4] = 1.0
    velocity = torch.tensor([[[1.0, 0.0], [0.0, 0.0]]])
    zeros = torch.zeros(1, 2, 12, 12)
    flow = torch.full((1, 2, 12, 12), 0.25)  # the scene's step flow (not a displacement: nothing moves by it here)
    moved, moved_flow = motion.move(logits, flow, zeros, zeros, vehicles, velocity, horizon=2)
    labels = moved.argmax(-3)[0]
    assert labels[5].tolist() == [0, 0, 0, 0, 1, 1, 2, 2, 0, 0, 0, 0]  # 2 px on; its old pixels are road
    torch.testing.assert_close(moved[0, VEHICLE, 5, 4:6], torch.full((2,), 7.0 + 4.0))  # the best other + margin
    torch.testing.assert_close(moved[0, VEHICLE, 5, 2:4], torch.full((2,), 5.0 - motion.SUPPRESSION))
    expected = flow.clone()
    expected[0, 0, 5, 3:5] += 1.0  # the flow into frame t+2 lies where the car was at t+1
    torch.testing.assert_close(moved_flow, expected)
    unmoved, unmoved_flow = motion.move(logits, flow, zeros, zeros, vehicles, torch.zeros_like(velocity), horizon=2)
    assert torch.equal(unmoved, logits) and torch.equal(unmoved_flow, flow)  # a car that stands still is left alone
    scene = torch.zeros(1, 2, 12, 12)
    scene[:, 1] = 2.0  # the scene moved 2 rows down since the present: the car moves with it, and on
    warped = _logits((7, slice(2, 4)))  # the logits the present path hands over, moved with the scene
    carried = motion.move(warped, flow, scene, zeros, vehicles, velocity, horizon=2)[0].argmax(-3)[0]
    assert carried[7].tolist()[2:6] == [0, 0, 1, 1] and (carried == VEHICLE).sum() == 2


def _tracking_model():
    cfg = PFPConfig.preset("debug").replace(decoder={"present_path": "warp", "odometry": True, "vehicle_motion": True,
                                                     "learned_flow": False})
    return cfg, build_model(cfg).eval()


def test_a_model_with_vehicle_motion_predicts_and_stays_causal():
    torch.manual_seed(0)
    cfg, model = _tracking_model()
    batch = random_batch(cfg, 2)
    batch.set(keys.LATENT, torch.randn(2, cfg.distribution.latent_dim))
    t = cfg.data.present_index
    with torch.no_grad():
        pred = model(batch.clone()).get(keys.PRED_SEGMENTATION)
        changed = batch.clone()
        changed.get(keys.PIXELS)[:, t + 1 :] = 0
        assert torch.equal(model(changed).get(keys.PRED_SEGMENTATION), pred)
        before = batch.clone()
        before.get(keys.PIXELS)[:, t - 1] = 0  # frame t-1 is what the cars are tracked against
        assert before.get(keys.PIXELS).shape[1] > t
        model(before)  # runs; whether its cars move depends on what the heads see


def test_vehicle_motion_needs_the_warp_and_the_odometry():
    with pytest.raises(ValueError, match="vehicle_motion=True tracks the cars"):
        PFPConfig.preset("debug").replace(decoder={"present_path": "warp", "vehicle_motion": True})


def test_the_search_covers_the_top_speed_in_the_view():
    assert VehicleMotion.for_view(VEHICLE, top_speed=15.0, frame_rate=5, metres_per_pixel=0.75).radius == 4
    assert VehicleMotion.for_view(VEHICLE, top_speed=30.0, frame_rate=5, metres_per_pixel=0.75).radius == 8
    assert VehicleMotion.for_view(VEHICLE, top_speed=15.0, frame_rate=5, metres_per_pixel=1.0).radius == 3
    cfg = PFPConfig.preset("debug").replace(decoder={"present_path": "warp", "odometry": True, "vehicle_motion": True,
                                                     "vehicle_top_speed": 40.0})
    data = cfg.data
    expected = -(-40.0 // (data.frame_rate * (data.metres_per_pixel or 1.0)))
    assert build_model(cfg).present_path.vehicle_motion.radius == expected
    with pytest.raises(ValueError, match="vehicle_top_speed is a speed in m/s > 0"):
        cfg.replace(decoder={"vehicle_top_speed": 0})
