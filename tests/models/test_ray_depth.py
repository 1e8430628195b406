"""The depth label's ray cast on class probabilities (decoder.present_depth="rays", decoder.depth_cast_weight)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pfp_rl import keys
from pfp_rl.config import PFPConfig
from pfp_rl.data.synthetic import random_batch
from pfp_rl.envs.labels import BLOCKING_CLASSES, CLASSES, OFF_ROAD, ROAD, VEHICLE, free_space_depth, view_rays
from pfp_rl.models import build_model
from pfp_rl.models.ray_depth import RayCastDepth


def _one_hot(seg: np.ndarray, k: int = len(CLASSES)) -> torch.Tensor:
    return torch.nn.functional.one_hot(torch.as_tensor(seg), k).permute(2, 0, 1).float()[None]


def test_certain_probabilities_give_the_label_exactly():
    rng = np.random.default_rng(0)
    seg = rng.choice([OFF_ROAD, ROAD, VEHICLE], size=(16, 16), p=[0.1, 0.85, 0.05])
    cast = RayCastDepth((16, 16), metres_per_pixel=0.75, blocking=BLOCKING_CLASSES)
    label, _ = free_space_depth(seg.ravel(), view_rays((16, 16), 0.75))
    torch.testing.assert_close(cast(_one_hot(seg)).exp().flatten(), torch.as_tensor(label, dtype=torch.float32))


def test_uncertain_pixels_give_the_expected_log_range_of_the_first_hit():
    """One bearing with two possible stops: hand-computed expectation over first hit at r1, at r2, or none."""
    cast = RayCastDepth((16, 16), metres_per_pixel=1.0, blocking=(OFF_ROAD,))
    rays = cast.rays
    bin_ = rays.bins[0]  # the top-left corner's bearing
    members = np.flatnonzero(rays.bins == bin_)
    near, far = members[np.argsort(rays.range_m[members])][[0, -1]]
    probs = torch.zeros(1, 2, 16, 16)
    probs[0, 1] = 1.0  # class 1 (not blocking) everywhere ...
    for pixel, p in ((near, 0.3), (far, 0.6)):  # ... but two pixels of the bearing are off-road with p
        r, c = divmod(int(pixel), 16)
        probs[0, :, r, c] = torch.tensor([p, 1 - p])
    expected = (0.3 * math.log(rays.range_m[near]) + 0.7 * 0.6 * math.log(rays.range_m[far])
                + 0.7 * 0.4 * math.log(rays.border[bin_]))
    out = cast(probs).flatten()
    assert out[members].tolist() == pytest.approx([expected] * len(members), rel=1e-5)
    others = np.flatnonzero(rays.bins != bin_)
    torch.testing.assert_close(out[others], torch.as_tensor(np.log(rays.border[rays.bins[others]])).float())


def test_gradient_is_finite_and_reaches_the_probabilities():
    cast = RayCastDepth((16, 16), metres_per_pixel=1.0, blocking=BLOCKING_CLASSES)
    logits = torch.randn(2, 3, len(CLASSES), 16, 16, requires_grad=True)
    out = cast(logits.softmax(-3))
    assert out.shape == (2, 3, 1, 16, 16)
    out.sum().backward()
    assert torch.isfinite(logits.grad).all() and logits.grad.abs().sum() > 0


def test_blocking_classes_beyond_the_model_are_ignored_and_a_wrong_size_is_refused():
    cast = RayCastDepth((16, 16), metres_per_pixel=1.0, blocking=BLOCKING_CLASSES)  # obstacle = 5
    probs = torch.zeros(1, 5, 16, 16)
    probs[:, ROAD] = 1.0
    torch.testing.assert_close(cast(probs).exp().flatten(), torch.as_tensor(cast.rays.border[cast.rays.bins]).float())
    with pytest.raises(ValueError, match=r"built for views of \(16, 16\) pixels; got probabilities \(1, 5, 8, 8\)"):
        cast(torch.zeros(1, 5, 8, 8))


def test_the_model_with_rays_anchors_its_depth_on_the_cast_of_its_present_segmentation():
    cfg = PFPConfig.preset("debug").replace(decoder={"present_path": "warp", "present_depth": "rays"})
    model = build_model(cfg).eval()
    batch = random_batch(cfg, 2, frames=cfg.data.past_frames)
    out = model(batch.clone())
    logits, _ = model.present_path.present(batch.get(keys.PIXELS))  # the present heads' logits
    cast = RayCastDepth(cfg.data.image_size, cfg.data.metres_per_pixel or 1.0, BLOCKING_CLASSES)
    n_f = cfg.data.future_frames  # zero-initialised corrections: every future depth is the present's
    torch.testing.assert_close(out.get(keys.PRED_DEPTH), cast(logits.softmax(-3)).exp()[:, None].expand(-1, n_f, -1, -1, -1))
    with pytest.raises(ValueError, match="present_depth='rays' is the present path's depth"):
        PFPConfig.preset("debug").replace(decoder={"present_path": "none", "present_depth": "rays"})
    with pytest.raises(ValueError, match="Unknown decoder.present_depth 'lidar'"):
        PFPConfig.preset("debug").replace(decoder={"present_path": "warp", "present_depth": "lidar"})


def _perturbed(model):
    """The zero-initialised corrections and flow given weights, so the future frames differ from the present."""
    with torch.no_grad():
        for p in model.parts["decoders"].parameters():
            p.add_(0.1 * torch.randn_like(p))
    return model


def test_depth_cast_weight_mixes_each_future_frames_own_cast_into_its_log_depth():
    torch.manual_seed(0)
    base = PFPConfig.preset("debug").replace(decoder={"present_path": "warp", "pinned_class": 4, "warp_depth": False})
    anchored = _perturbed(build_model(base)).eval()
    batch = random_batch(base, 2, frames=base.data.past_frames)
    batch.set(keys.LATENT, torch.randn(2, base.distribution.latent_dim))
    out = anchored(batch.clone())
    cast = RayCastDepth(base.data.image_size, base.data.metres_per_pixel or 1.0, BLOCKING_CLASSES)
    own_cast = cast(out.get(keys.PRED_SEGMENTATION).softmax(-3))  # [B, N_f, 1, H, W], frame by frame
    assert not torch.allclose(own_cast[:, 0], own_cast[:, -1])  # the predicted scene, hence its cast, moves
    for weight in (0.5, 1.0):
        mixed = build_model(base.replace(decoder={"depth_cast_weight": weight})).eval()
        mixed.load_state_dict(anchored.state_dict())  # no weights of its own: the same state dict loads
        depth = mixed(batch.clone()).get(keys.PRED_DEPTH)
        expected = weight * own_cast + (1 - weight) * out.get(keys.PRED_DEPTH).log()
        torch.testing.assert_close(depth.log(), expected, atol=1e-5, rtol=1e-5)


def test_depth_cast_weight_is_refused_outside_zero_to_one_and_without_a_present_path():
    with pytest.raises(ValueError, match=r"depth_cast_weight is a weight in \[0, 1\].*got 1.5"):
        PFPConfig.preset("debug").replace(decoder={"present_path": "warp", "depth_cast_weight": 1.5})
    with pytest.raises(ValueError, match="mixes the cast into the present path's depth"):
        PFPConfig.preset("debug").replace(decoder={"depth_cast_weight": 0.5})
