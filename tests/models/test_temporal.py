"""Temporal models (pfp_rl.models.temporal) and the dynamics module (pfp_rl.models.dynamics)."""
from __future__ import annotations

from collections import Counter

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from pfp_rl.config import TEMPORAL_BLOCK_ABLATIONS, TEMPORAL_MODELS
from pfp_rl.models.dynamics import Dynamics
from pfp_rl.models.layers import ResidualBlock2d
from pfp_rl.models.temporal import FrameConv3d, TemporalBlock, _causal_time_mean, _GlobalContext, make_temporal_layer

N, C, S, H, W = 2, 8, 5, 8, 8
# Frames each single layer sees with kernel (k_t, 3, 3); None: the recurrent ConvGRU sees all the past.
RECEPTIVE_FIELD = {
    "temporal_block": lambda kt: kt,
    "res3d": lambda kt: 2 * (kt - 1) + 1,
    "convgru": lambda kt: None,
    "s3d": lambda kt: kt,
    "static": lambda kt: 1,
}


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(0)


def _input() -> torch.Tensor:
    return torch.randn(N, C, S, H, W)


@pytest.mark.parametrize("model", TEMPORAL_MODELS)
@pytest.mark.parametrize("out_channels", [C, 12])
def test_output_shape(model: str, out_channels: int) -> None:
    layer = make_temporal_layer(model, C, out_channels)
    assert layer(_input()).shape == (N, out_channels, S, H, W)


@pytest.mark.parametrize("model", TEMPORAL_MODELS)
def test_odd_spatial_size(model: str) -> None:
    # 7x5 is not divisible by 4: the adaptive global pools must still work.
    assert make_temporal_layer(model, C, C)(torch.randn(1, C, 3, 7, 5)).shape == (1, C, 3, 7, 5)


@pytest.mark.parametrize("model", TEMPORAL_MODELS)
@pytest.mark.parametrize("kt", [2, 3])
def test_causal_with_expected_receptive_field(model: str, kt: int) -> None:
    """Changing input frame s changes output frames s .. s + rf - 1 and no others."""
    layer = make_temporal_layer(model, C, C, kernel=(kt, 3, 3)).eval()  # BatchNorm on running stats
    x = _input()
    changed_frame = 1
    x2 = x.clone()
    x2[:, :, changed_frame] = torch.randn(N, C, H, W)
    with torch.no_grad():
        diff = (layer(x) - layer(x2)).abs().amax(dim=(0, 1, 3, 4))  # [S]
    rf = RECEPTIVE_FIELD[model](kt) or S
    affected = [changed_frame <= s < changed_frame + rf for s in range(S)]
    assert [bool(d > 1e-6) for d in diff] == affected, diff


@pytest.mark.parametrize("model", TEMPORAL_MODELS)
def test_gradients_finite_and_nonzero(model: str) -> None:
    layer = make_temporal_layer(model, C, 12).train()
    layer(_input()).sum().backward()
    for name, p in layer.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def _kernel_counts(module: nn.Module) -> Counter:
    return Counter(m.kernel_size for m in module.modules() if isinstance(m, nn.Conv3d))


@pytest.mark.parametrize("ablation", sorted(TEMPORAL_BLOCK_ABLATIONS))
def test_temporal_block_ablation_branches(ablation: str) -> None:
    flags = TEMPORAL_BLOCK_ABLATIONS[ablation]
    block = make_temporal_layer("temporal_block", C, C, kernel=(2, 3, 3), **flags)
    counts = _kernel_counts(block)
    expected = {(1, 3, 3), (2, 3, 3)}
    if flags["horizontal_motion"]:
        expected.add((2, 1, 3))
    if flags["vertical_motion"]:
        expected.add((2, 3, 1))
    assert {k for k in counts if k != (1, 1, 1)} == expected
    assert all(counts[k] == 1 for k in expected)
    pools = 3 if flags["global_context"] else 0
    # One 1x1x1 compression per local branch, one per global pool, one final fusion (no projection: C -> C).
    assert counts[(1, 1, 1)] == len(expected) + pools + 1
    assert (block.context is not None) == flags["global_context"]
    assert block(_input()).shape == (N, C, S, H, W)


def test_temporal_block_projection_when_channels_change() -> None:
    assert _kernel_counts(TemporalBlock(C, 12))[(1, 1, 1)] == _kernel_counts(TemporalBlock(C, C))[(1, 1, 1)] + 1


def test_unknown_model_lists_choices() -> None:
    with pytest.raises(ValueError, match=r"Unknown temporal model 'lstm'.*'temporal_block'.*'static'"):
        make_temporal_layer("lstm", C, C)


def test_ablation_flags_rejected_for_comparison_models() -> None:
    with pytest.raises(ValueError, match=r"only apply to model 'temporal_block', got model 'res3d'"):
        make_temporal_layer("res3d", C, C, global_context=False)


@pytest.mark.parametrize("kernel", [(2, 2, 3), (2, 3), (0, 3, 3)])
def test_bad_kernel(kernel: tuple[int, ...]) -> None:
    with pytest.raises(ValueError, match="kernel"):
        make_temporal_layer("temporal_block", C, C, kernel=kernel)


@pytest.mark.parametrize("model", TEMPORAL_MODELS)
@pytest.mark.parametrize("lead", [(), (2,), (2, 3)])
def test_dynamics_leading_dims(model: str, lead: tuple[int, ...]) -> None:
    dynamics = Dynamics(C, (C, 12), model=model, residual_convs=1).eval()
    x = torch.randn(*lead, S, C, H, W)
    with torch.no_grad():
        z = dynamics(x)
        assert z.shape == (*lead, S, 12, H, W)
        assert dynamics.out_channels == 12
        # The leading dims are only a batch: same result as a flat batch.
        flat = dynamics(x.reshape(-1, S, C, H, W))
    torch.testing.assert_close(z, flat.reshape(z.shape))


def test_dynamics_structure() -> None:
    dynamics = Dynamics(C, (8, 10, 12), residual_convs=2, **TEMPORAL_BLOCK_ABLATIONS["iv"])
    assert len(dynamics.temporal) == 3
    assert all(isinstance(layer, TemporalBlock) and layer.context is None for layer in dynamics.temporal)
    # residual_convs blocks in each of the 2 gaps between the 3 temporal layers, none after the last.
    assert [sum(isinstance(m, ResidualBlock2d) for m in gap) for gap in dynamics.spatial] == [2, 2]


def test_dynamics_is_causal() -> None:
    dynamics = Dynamics(C, (C, C), residual_convs=1).eval()
    x = torch.randn(1, S, C, H, W)
    x2 = x.clone()
    x2[:, 3] += 1.0
    with torch.no_grad():
        torch.testing.assert_close(dynamics(x)[:, :3], dynamics(x2)[:, :3])


def test_dynamics_wrong_channels() -> None:
    dynamics = Dynamics(C, (C,), residual_convs=0)
    with pytest.raises(ValueError, match=r"C=8, h, w\], got \(2, 5, 6, 8, 8\)"):
        dynamics(torch.randn(2, S, 6, H, W))


def test_dynamics_wrong_ndim() -> None:
    dynamics = Dynamics(C, (C,), residual_convs=0)
    with pytest.raises(ValueError, match=r"\[\*, S, C=8, h, w\], got \(8, 8, 8\)"):
        dynamics(torch.randn(C, H, W))


def test_dynamics_needs_a_layer() -> None:
    with pytest.raises(ValueError, match=r"at least one temporal layer, got channels=\(\)"):
        Dynamics(C, ())


@pytest.mark.parametrize("kernel", [(1, 1, 1), (2, 3, 3), (2, 1, 3), (3, 3, 1), (1, 3, 3)])
@pytest.mark.parametrize("channels_last", [False, True])
def test_frame_conv3d_equals_conv3d(kernel: tuple[int, int, int], channels_last: bool) -> None:
    torch.manual_seed(0)
    conv = FrameConv3d(5, 7, kernel)
    x = torch.randn(2, 5, 4 + kernel[0] - 1, 6, 8)
    if channels_last:
        x = x.to(memory_format=torch.channels_last_3d)
    x.requires_grad_(True)
    ours = conv(x)
    reference = F.conv3d(x, conv.weight, padding=conv.padding)
    assert ours.shape == (2, 7, 4, 6, 8)
    torch.testing.assert_close(ours, reference, rtol=1e-5, atol=1e-5)
    grad_ours = torch.autograd.grad(ours.square().sum(), (x, conv.weight))
    grad_ref = torch.autograd.grad(reference.square().sum(), (x, conv.weight))
    for a, b in zip(grad_ours, grad_ref):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)


def test_causal_time_mean_by_hand() -> None:
    x = torch.tensor([1.0, 3.0, 5.0, 7.0]).view(1, 1, 4, 1, 1)
    # kt = 2: frame 0 alone, then pairs; kt = 3: growing window up to 3 frames
    assert _causal_time_mean(x, 2).flatten().tolist() == [1.0, 2.0, 4.0, 6.0]
    assert _causal_time_mean(x, 3).flatten().tolist() == [1.0, 2.0, 3.0, 5.0]
    assert _causal_time_mean(x, 1).flatten().tolist() == [1.0, 3.0, 5.0, 7.0]


def test_global_context_matches_3d_pooling_and_trilinear_upsampling() -> None:
    """The per-frame 2D ops give the values of the paper's 3D pooling / upsampling formulation."""
    torch.manual_seed(0)
    head = _GlobalContext(6, 4, kt=2).eval()
    x = torch.randn(2, 6, 5, 8, 8).to(memory_format=torch.channels_last_3d)
    s, h, w = x.shape[2:]
    expected = []
    for size, conv in zip((1, 2, 4), head.convs):
        pooled = F.adaptive_avg_pool3d(x, (s, size, size))
        shifted = torch.cat([pooled[:, :, :1], pooled[:, :, :-1]], dim=2)
        count = torch.tensor([1.0, 2, 2, 2, 2]).view(s, 1, 1)
        mean = (pooled + torch.where(torch.arange(s).view(s, 1, 1) > 0, shifted, 0.0)) / count
        expected.append(F.interpolate(conv(mean), size=(s, h, w), mode="trilinear", align_corners=False))
    torch.testing.assert_close(head(x), torch.cat(expected, dim=1), rtol=1e-5, atol=1e-5)
