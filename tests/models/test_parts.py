"""Plain nn.Module parts: shapes over batch dims, errors, and the behaviour the paper specifies."""
from __future__ import annotations

import pytest
import torch

from pfp_rl.models.control import ControlHead
from pfp_rl.models.decoders import FutureDecoders
from pfp_rl.models.distributions import FutureDistribution, PresentDistribution
from pfp_rl.models.future import FuturePredictor
from pfp_rl.models.perception import PerceptionEncoder, SingleFrameHeads


def _encoder(**kw):
    return PerceptionEncoder(stage_channels=(8, 16), out_channels=16, motion_channels=4, **kw)


@pytest.mark.parametrize("lead", [(), (2,), (2, 3)])
def test_perception_shapes_over_batch_dims(lead):
    enc = _encoder()
    x = torch.randint(0, 255, (*lead, 5, 3, 32, 32), dtype=torch.uint8)
    assert enc(x).shape == (*lead, 5, 16, 8, 8)


def test_perception_uint8_and_float_agree():
    enc = _encoder().eval()
    x = torch.randint(0, 255, (1, 3, 3, 32, 32), dtype=torch.uint8)
    torch.testing.assert_close(enc(x), enc(x.float() / 255))


def test_perception_motion_branch_is_causal():
    enc = _encoder().eval()
    x = torch.rand(1, 4, 3, 32, 32)
    y = x.clone()
    y[:, 2] = torch.rand(3, 32, 32)
    a, b = enc(x), enc(y)
    torch.testing.assert_close(a[:, :2], b[:, :2])
    assert not torch.allclose(a[:, 2], b[:, 2])


@pytest.mark.parametrize(
    "shape,match",
    [((2, 5, 1, 32, 32), r"\[\*, S, 3, H, W\], got \(2, 5, 1, 32, 32\)"), ((2, 5, 3, 30, 32), "not divisible")],
)
def test_perception_bad_shapes(shape, match):
    with pytest.raises(ValueError, match=match):
        _encoder()(torch.zeros(shape))


def test_perception_rejects_nan():
    x = torch.rand(1, 2, 3, 32, 32)
    x[0, 1, 0, 3, 3] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        _encoder()(x)


def test_freeze_semantic_keeps_bn_in_eval_and_no_grad():
    enc = _encoder()
    enc.freeze_semantic()
    enc.train()
    assert not any(p.requires_grad for p in enc.semantic.parameters())
    assert all(p.requires_grad for p in enc.motion.parameters())
    assert not enc.semantic.training


def test_single_frame_heads():
    enc = _encoder()
    heads = SingleFrameHeads(enc.semantic_channels, num_classes=6, channels=(8, 8, 4), output_size=(32, 32))
    seg, depth = heads(enc.encode_frames(torch.zeros(3, 3, 32, 32, dtype=torch.uint8)))
    assert seg.shape == (3, 6, 32, 32) and depth.shape == (3, 1, 32, 32) and (depth > 0).all()


def test_distributions_shapes_floor_and_offsets():
    z = torch.randn(2, 7, 12, 8, 8)
    present = PresentDistribution(12, present_index=2, latent_dim=4, channels=(8, 8), min_scale=0.1)
    loc, scale = present(z)
    assert loc.shape == scale.shape == (2, 4) and (scale >= 0.1).all()
    future = FutureDistribution(12, present_index=2, offsets=(0, 3, 4), latent_dim=4, channels=(8, 8), min_scale=0.1)
    assert future.indices.tolist() == [2, 5, 6]
    f_loc, _ = future(z)
    assert f_loc.shape == (2, 4)
    # The present distribution sees only z_t.
    z2 = z.clone()
    z2[:, 3:] += 1
    torch.testing.assert_close(present.eval()(z2)[0], present(z)[0])
    with pytest.raises(ValueError, match="needs 7 frames"):
        future(z[:, :5])


@pytest.mark.parametrize("lead", [(), (3,)])
def test_future_predictor_step_and_rollout_agree(lead):
    g = FuturePredictor(8, latent_dim=4, layers=2, residual_convs=1).eval()
    latent, z = torch.randn(*lead, 4), torch.randn(*lead, 8, 6, 6)
    out = g.rollout(latent, z, steps=3)
    assert out.shape == (*lead, 3, 8, 6, 6)
    state = g.initial_state(z)
    assert state.shape == (*lead, 2, 8, 6, 6)
    for i in range(3):
        step_out, state = g.step(latent, state)
        torch.testing.assert_close(step_out, out[..., i, :, :, :])


def test_future_predictor_latent_and_action_change_the_future():
    g = FuturePredictor(8, latent_dim=4, layers=2, residual_convs=1, action_dim=2).eval()
    z = torch.randn(1, 8, 6, 6)
    latent = torch.randn(1, 4)
    left = torch.tensor([[[0.0, -1.0]] * 3])
    right = torch.tensor([[[0.0, 1.0]] * 3])
    assert not torch.allclose(g.rollout(latent, z, steps=3, actions=left), g.rollout(latent, z, steps=3, actions=right))
    assert not torch.allclose(g.rollout(latent, z, steps=3, actions=left), g.rollout(-latent, z, steps=3, actions=left))
    with pytest.raises(ValueError, match="action-conditioned"):
        g.rollout(latent, z, steps=3)


def test_decoders_run_all_frames_at_once():
    dec = FutureDecoders(8, num_classes=6, channels=(8, 8, 4), output_size=(32, 32))
    seg, depth, flow = dec(torch.randn(2, 4, 8, 8, 8))
    assert seg.shape == (2, 4, 6, 32, 32) and depth.shape == (2, 4, 1, 32, 32) and flow.shape == (2, 4, 2, 32, 32)
    assert (depth > 0).all()


def test_control_head_selects_command_branch():
    head = ControlHead(8, num_commands=3, conv_channels=(8, 8), trunk=(16,), branch=(8,)).eval()
    z = torch.randn(4, 8, 8, 8)
    every = head.forward_all(z)
    assert every.shape == (4, 3, 4)
    command = torch.tensor([0, 1, 2, 1])
    torch.testing.assert_close(head(z, command), every[torch.arange(4), command])
    with pytest.raises(ValueError, match=r"command values must be in \[0, 3\)"):
        head(z, torch.tensor([0, 1, 3, 0]))
    with pytest.raises(ValueError, match="batch shape"):
        head(z, torch.tensor([0, 1]))


def test_control_head_speed_input_is_the_normalised_measured_speed():
    torch.manual_seed(0)
    head = ControlHead(8, num_commands=2, conv_channels=(8,), trunk=(16,), branch=(8,), speed_offset=10.0,
                       speed_scale=5.0, speed_input=True).eval()
    assert head.trunk[0].in_features == 8 + 1
    z, command = torch.randn(3, 8, 8, 8), torch.tensor([0, 1, 0])
    slow, fast = head(z, command, torch.full((3, 1), 10.0)), head(z, command, torch.full((3, 1), 30.0))
    assert not torch.allclose(slow, fast)  # the speed reaches the outputs
    # speed 10 is 0 after (v - offset) / scale: the same trunk input as the pooled features alone
    features = head.encoder(z)
    expected = head.trunk(torch.cat([features, torch.zeros(3, 1)], -1))
    torch.testing.assert_close(head.trunk(torch.cat([features, (torch.full((3, 1), 10.0) - 10.0) / 5.0], -1)), expected)
    with pytest.raises(ValueError, match=r"reads the ego's speed \(control.speed_input=True\): pass speed \[\*, 1\]"):
        head(z, command)


def test_control_head_pool_grid_keeps_where_things_are():
    torch.manual_seed(0)
    z = torch.zeros(2, 8, 8, 8)
    z[0, :, 2:6, 0:2] = 1.0  # the same blob on the left ...
    z[1, :, 2:6, 6:8] = 1.0  # ... and on the right
    grid = ControlHead(8, num_commands=1, conv_channels=(8,), trunk=(16,), branch=(8,), pool_size=4).eval()
    assert grid.trunk[0].in_features == 8 * 4 * 4
    cells = grid.encoder(z).reshape(2, 8, 4, 4).abs().sum(1)  # activity per grid cell [2, 4, 4]
    assert cells[0, :, 0].sum() > 0 and cells[0, :, 3].sum() == 0  # left blob: left cells only
    assert cells[1, :, 3].sum() > 0 and cells[1, :, 0].sum() == 0
    assert ControlHead(8, num_commands=1, conv_channels=(8,), trunk=(16,), branch=(8,)).trunk[0].in_features == 8


def test_decoders_decode_named_heads_like_forward() -> None:
    torch.manual_seed(0)
    decoders = FutureDecoders(12, num_classes=6, channels=(8, 8, 4), output_size=(32, 32)).eval()
    g = torch.randn(2, 3, 12, 8, 8)
    segmentation, depth, flow = decoders(g)
    seg_only, flow_only = decoders.decode(g, ("segmentation", "flow"))
    torch.testing.assert_close(seg_only, segmentation)
    torch.testing.assert_close(flow_only, flow)
    (depth_only,) = decoders.decode(g, ("depth",))
    torch.testing.assert_close(depth_only, depth)
    with pytest.raises(ValueError, match="Unknown decoder heads"):
        decoders.decode(g, ("semantics",))
