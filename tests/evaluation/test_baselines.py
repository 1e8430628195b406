"""Baselines without learning: Repeat frame, constant motion and the true-flow warp on hand-made scenes."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from pfp_rl import keys
from pfp_rl.evaluation.baselines import MOVING_CLASSES, constant_motion, repeat_frame, warp_present, warp_true_flow

T, N_F, H, W = 2, 4, 24, 20  # present index t = 2: frames 0, 1, 2 past, 3..6 future
ROAD, VEHICLE, OBSTACLE = 1, 3, 5


def _scene(flow_per_frame: torch.Tensor | None = None, b: int = 2) -> TensorDict:
    """A road with a 2x3 vehicle at rows 4-5, columns 9-11 in every frame; flow [S, 2] per frame, uniform."""
    s = T + 1 + N_F
    seg = torch.full((b, s, H, W), ROAD)
    seg[:, :, 4:6, 9:12] = VEHICLE
    depth = torch.arange(1.0, 1.0 + H * W).view(1, 1, 1, H, W).expand(b, s, 1, H, W).clone()
    flow = torch.zeros(b, s, 2, H, W)
    if flow_per_frame is not None:
        flow += flow_per_frame.view(1, s, 2, 1, 1)
    return TensorDict({keys.SEGMENTATION: seg, keys.DEPTH: depth,
                       keys.DEPTH_VALID: torch.ones(b, s, 1, H, W, dtype=torch.bool), keys.FLOW: flow,
                       keys.FLOW_VALID: torch.ones(b, s, 1, H, W, dtype=torch.bool)}, batch_size=[b])


def test_moving_classes_are_the_bev_ones():
    bev = pytest.importorskip("pfp_rl.envs.bev")
    assert MOVING_CLASSES == (bev.VEHICLE, bev.EGO, bev.OBSTACLE)


def test_a_translating_square_lands_where_it_should_after_n_steps():
    step = torch.tensor([2.0, 1.0])  # 2 columns right, 1 row down per frame
    batch = _scene(step.expand(T + 1 + N_F, 2))
    out = constant_motion(batch, present_index=T, future_frames=N_F)
    assert out["segmentation"].shape == (2, N_F, H, W) and out["flow"].shape == (2, N_F, 2, H, W)
    for k in range(1, N_F + 1):  # far enough from the border that its old place is covered again
        seg = out["segmentation"][:, k - 1]
        rows, cols = torch.nonzero(seg[0] == VEHICLE, as_tuple=True)
        assert set(zip(rows.tolist(), cols.tolist())) == {(4 + k + r, 9 + 2 * k + c) for r in range(2) for c in range(3)}
        # its depth came with it
        assert out["depth"][0, k - 1, 0, 4 + k, 9 + 2 * k] == batch[keys.DEPTH][0, T, 0, 4, 9]
        assert torch.equal(seg[0], seg[1])


def test_a_static_scene_equals_repeat_frame():
    batch = _scene()  # zero flow everywhere
    batch[keys.DEPTH_VALID][:, :, :, :2] = False  # and some invalid depth, filled the same way
    warped = constant_motion(batch, present_index=T, future_frames=N_F)
    repeated = repeat_frame(batch, present_index=T, future_frames=N_F)
    for task in ("segmentation", "depth", "flow"):
        assert torch.equal(warped[task], repeated[task]), task


def test_the_motion_is_the_last_observed_flow_not_a_future_one():
    # a sampled frame's flow is the displacement that leads to it (pfp_rl.data.sampling.flows_into_frames)
    flows = torch.zeros(T + 1 + N_F, 2)
    flows[T] = torch.tensor([1.0, 0.0])  # t-1 -> t: one column right
    flows[T + 1:] = torch.tensor([0.0, 3.0])  # the future moves down instead
    batch = _scene(flows)
    seg = constant_motion(batch, present_index=T, future_frames=N_F)["segmentation"][0, -1]
    assert seg[4, 9 + N_F] == VEHICLE and seg[4, 11 + N_F] == VEHICLE
    oracle = warp_true_flow(batch, present_index=T, future_frames=N_F)["segmentation"][0, -1]
    assert oracle[4 + 3 * N_F, 9] == VEHICLE and oracle[5 + 3 * N_F, 11] == VEHICLE
    assert seg[4 + 3 * N_F, 9] == ROAD and oracle[4, 9 + N_F] == ROAD


def test_a_moving_class_wins_a_collision_over_a_static_one():
    seg = torch.full((1, 1, 4), ROAD)
    seg[0, 0, 0] = VEHICLE
    step = torch.zeros(1, 1, 2, 1, 4)
    step[0, 0, 0, 0, 0] = 2.0  # the vehicle jumps onto column 2, the road there stays put
    for order in (VEHICLE, OBSTACLE):
        seg[0, 0, 0] = order
        out = warp_present(seg, torch.ones(1, 1, 1, 4), torch.zeros(1, 2, 1, 4), step)
        assert out["segmentation"][0, 0, 0].tolist() == [order, ROAD, order, ROAD]
    # and wins whichever side it comes from: a road pixel moving onto a still vehicle loses
    seg = torch.tensor([[[ROAD, ROAD, VEHICLE, ROAD]]])
    out = warp_present(seg, torch.ones(1, 1, 1, 4), torch.zeros(1, 2, 1, 4), step)
    assert out["segmentation"][0, 0, 0].tolist() == [ROAD, ROAD, VEHICLE, ROAD]


def test_pixels_without_a_source_keep_the_present_values():
    seg = torch.tensor([[[ROAD, VEHICLE, ROAD, ROAD]]])
    depth = torch.tensor([[[[5.0, 6.0, 7.0, 8.0]]]])
    flow = torch.arange(8.0).view(1, 2, 1, 4)
    step = torch.zeros(1, 1, 2, 1, 4)
    step[0, 0, 0, 0, 1] = 1.0  # only the vehicle moves, one column right
    out = warp_present(seg, depth, flow, step)
    assert out["segmentation"][0, 0, 0].tolist() == [ROAD, VEHICLE, VEHICLE, ROAD]  # column 1: nobody lands
    assert out["depth"][0, 0, 0, 0].tolist() == [5.0, 6.0, 6.0, 8.0]
    assert out["flow"][0, 0, :, 0].tolist() == [[0.0, 1.0, 1.0, 3.0], [4.0, 5.0, 5.0, 7.0]]


def test_invalid_displacements_do_not_move_and_leaving_pixels_are_dropped():
    seg = torch.tensor([[[VEHICLE, ROAD, ROAD, VEHICLE]]])
    step = torch.full((1, 1, 2, 1, 4), 0.0)
    step[0, 0, 0] = 1.0  # everything one column right
    valid = torch.ones(1, 1, 1, 1, 4, dtype=torch.bool)
    valid[..., 0] = False  # but the first vehicle's flow is unknown: it stays
    out = warp_present(seg, torch.ones(1, 1, 1, 4), torch.zeros(1, 2, 1, 4), step, displacement_valid=valid)
    assert out["segmentation"][0, 0, 0].tolist() == [VEHICLE, ROAD, ROAD, ROAD]  # the last one left the image


def test_the_oracle_with_constant_true_flows_equals_constant_motion():
    batch = _scene(torch.tensor([1.4, -0.6]).expand(T + 1 + N_F, 2))
    batch[keys.FLOW][:, :, :, 8:] *= 0.5  # not uniform: the sampling along the track matters
    a = constant_motion(batch, present_index=T, future_frames=N_F)
    b = warp_true_flow(batch, present_index=T, future_frames=N_F)
    assert not torch.equal(a["segmentation"], repeat_frame(batch, present_index=T, future_frames=N_F)["segmentation"])
    for task in a:
        assert torch.equal(a[task], b[task]), task


def test_constant_motion_needs_a_past_frame():
    with pytest.raises(ValueError, match="present_index=0"):
        constant_motion(_scene(), present_index=0, future_frames=N_F)
