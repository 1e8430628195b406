"""The present-frame path into the decoders (issue 11): warping, zero-initialised start, causality, pinning."""
from __future__ import annotations

import pytest
import torch
from torch import nn

from pfp_rl import keys
from pfp_rl.config import PFPConfig
from pfp_rl.losses import PFPLoss
from pfp_rl.model import build_model
from pfp_rl.models.decoders import FutureDecoders
from pfp_rl.models.present_path import PresentAnchoredDecoders, backward_warp
from pfp_rl.synthetic import random_batch


def _config(path: str, **decoder) -> PFPConfig:
    return PFPConfig.preset("debug").replace(decoder={"present_path": path, **decoder})


def test_backward_warp_moves_a_square_by_the_flow_each_step():
    image = torch.zeros(1, 1, 12, 12)
    image[..., 2:4, 1:3] = 1.0
    flow = torch.zeros(1, 2, 12, 12)
    flow[:, 0], flow[:, 1] = 2.0, 1.0  # 2 columns right, 1 row down per step
    moved = image
    for _ in range(3):
        moved = backward_warp(moved, flow)
    expected = torch.zeros_like(image)
    expected[..., 5:7, 7:9] = 1.0
    torch.testing.assert_close(moved, expected, atol=1e-5, rtol=0)  # grid coordinates round in float32
    torch.testing.assert_close(backward_warp(image, torch.zeros_like(flow)), image, atol=1e-5, rtol=0)


def test_backward_warp_half_pixel_flow_interpolates():
    image = torch.zeros(1, 1, 4, 4)
    image[..., 1, 1] = 1.0
    flow = torch.zeros(1, 2, 4, 4)
    flow[:, 0] = 0.5
    out = backward_warp(image, flow)[0, 0, 1]
    assert out.tolist() == pytest.approx([0.0, 0.5, 0.5, 0.0])


def test_backward_warp_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match=r"flow \[\*, 2, H, W\]"):
        backward_warp(torch.zeros(1, 3, 8, 8), torch.zeros(1, 3, 8, 8))


@pytest.mark.parametrize("path", ["repeat", "warp"])
def test_zero_initialised_corrections_reproduce_the_present_frame_prediction(path):
    cfg = _config(path, pinned_class=4)
    model = build_model(cfg).eval()
    out = model(random_batch(cfg, 2, frames=cfg.data.past_frames))
    heads, encoder = model.parts["present_heads"], model.parts["perception"]
    present = out.get(keys.FEATURES)[:, cfg.data.present_index, : encoder.semantic_channels]
    logits, depth = heads(present)
    n_f = cfg.data.future_frames
    assert torch.equal(out.get(keys.PRED_SEGMENTATION), logits[:, None].expand(-1, n_f, -1, -1, -1))
    torch.testing.assert_close(out.get(keys.PRED_DEPTH), depth[:, None].expand(-1, n_f, -1, -1, -1))
    if path == "warp":
        assert torch.equal(out.get(keys.PRED_FLOW), torch.zeros_like(out.get(keys.PRED_FLOW)))


@pytest.mark.parametrize("path", ["repeat", "warp"])
def test_present_path_is_causal(path):
    cfg = _config(path, pinned_class=4)
    model = build_model(cfg).eval()
    with torch.no_grad():  # give the zero-initialised heads weights, so every path carries signal
        for p in model.parts["decoders"].parameters():
            p.add_(0.1 * torch.randn_like(p))
    batch = random_batch(cfg, 2)
    batch.set(keys.LATENT, torch.randn(2, cfg.distribution.latent_dim))
    t = cfg.data.present_index
    changed_future, changed_past = batch.clone(), batch.clone()
    changed_future.get(keys.PIXELS)[:, t + 1 :] = 0
    changed_past.get(keys.PIXELS)[:, t] = 0
    pred = model(batch.clone()).get(keys.PRED_SEGMENTATION)
    assert torch.equal(model(changed_future).get(keys.PRED_SEGMENTATION), pred)
    assert not torch.allclose(model(changed_past).get(keys.PRED_SEGMENTATION), pred)


class _FixedHeads(nn.Module):
    """Present 'heads' returning given logits and a depth of 1 m, whatever the features."""

    def __init__(self, logits: torch.Tensor) -> None:
        super().__init__()
        self.logits = logits

    def forward(self, features):
        lead = features.shape[:-3]
        logits = self.logits.expand(*lead, *self.logits.shape)
        return logits, torch.ones(*lead, 1, *self.logits.shape[-2:])


def _anchored(pinned_class, flow_xy=(1.0, 0.0)):
    """A warp path on 8x8 images: class 1 everywhere, class 2 (the 'ego') at pixel (4, 4), uniform flow."""
    decoders = FutureDecoders(4, num_classes=3, channels=(4, 4, 4), output_size=(8, 8))
    PresentAnchoredDecoders.zero_corrections(decoders, warp=True)
    decoders.flow.head.bias.data = torch.tensor(flow_xy)
    logits = torch.full((3, 8, 8), -10.0)
    logits[1] = 10.0
    logits[1, 4, 4], logits[2, 4, 4] = -10.0, 10.0
    return PresentAnchoredDecoders(decoders.eval(), _FixedHeads(logits), semantic_channels=4, present_index=0,
                                   warp=True, pinned_class=pinned_class)


def test_pinned_class_stays_where_it_is_while_the_scene_moves():
    g, features = torch.zeros(1, 3, 4, 2, 2), torch.zeros(1, 1, 4, 2, 2)
    labels = _anchored(pinned_class=2)(g, features)[0].argmax(-3)  # [1, 3, 8, 8]
    assert (labels[0, :, 4, 4] == 2).all()
    free = _anchored(pinned_class=None)(g, features)[0].argmax(-3)
    assert free[0, 0, 4, 5] == 2 and free[0, 2, 4, 7] == 2  # unpinned, the ego drifts one pixel a step


def test_present_path_trains_end_to_end_and_the_perception_stays_frozen():
    cfg = _config("warp", pinned_class=4)
    model = build_model(cfg)
    model.freeze_perception()
    loss = PFPLoss.from_config(model, cfg)
    total = sum(loss(random_batch(cfg, 2)).values())
    total.backward()
    heads = model.parts["present_heads"]
    assert all(p.grad is None for p in heads.parameters())
    model.train()
    assert not heads.training
    flow_head = model.parts["decoders"].flow.head.weight
    assert flow_head.grad is not None and flow_head.grad.abs().sum() > 0


def test_world_model_env_refuses_a_present_path_model_clearly():
    from pfp_rl.envs.world_model import PFPWorldModelEnv

    with pytest.raises(ValueError, match="present_path='none'"):
        PFPWorldModelEnv(build_model(_config("warp")))


def test_unknown_present_path_is_refused():
    with pytest.raises(ValueError, match="Unknown decoder.present_path 'skip'"):
        _config("skip")


def test_the_paper_model_is_unchanged_by_the_option():
    cfg = PFPConfig.preset("debug")
    assert cfg.decoder.present_path == "none"
    model = build_model(cfg)
    assert "present_heads" not in model.parts
    assert model.parts["decoders"].segmentation.head.weight.abs().sum() > 0  # not zeroed
