"""The present-frame path into the decoders (issue 11): warping, zero-initialised start, causality, pinning."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from pfp_rl import keys
from pfp_rl.config import PFPConfig
from pfp_rl.data.synthetic import random_batch
from pfp_rl.models import build_model
from pfp_rl.models.decoders import FutureDecoders
from pfp_rl.models.present_path import PresentAnchoredDecoders
from pfp_rl.models.warp import backward_warp
from pfp_rl.models.rigid_flow import rigid_flow_field
from pfp_rl.objectives import PFPLoss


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


@pytest.mark.parametrize("path,stage", [("repeat", -1), ("warp", -1), ("warp", 0)])
def test_zero_initialised_corrections_reproduce_the_present_frame_prediction(path, stage):
    cfg = _config(path, pinned_class=4, present_stage=stage)
    model = build_model(cfg).eval()
    batch = random_batch(cfg, 2, frames=cfg.data.past_frames)
    out = model(batch.clone())
    heads, encoder = model.parts["present_heads"], model.parts["perception"]
    pixels = batch.get(keys.PIXELS)[:, cfg.data.present_index]
    logits, depth = heads(encoder.encode_frames(pixels, stage=cfg.decoder.present_stage))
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
    """Present 'heads' returning given logits and depth (default 1 m), whatever the features."""

    def __init__(self, logits: torch.Tensor, depth: torch.Tensor | None = None) -> None:
        super().__init__()
        self.logits = logits
        self.depth = torch.ones(1, *logits.shape[-2:]) if depth is None else depth

    def forward(self, features):
        lead = features.shape[:-3]
        return self.logits.expand(*lead, *self.logits.shape), self.depth.expand(*lead, *self.depth.shape)


def _anchored(pinned_class, flow_xy=(1.0, 0.0), pin_segmentation=False, **options):
    from pfp_rl.models.perception import PerceptionEncoder

    """A warp path on 8x8 images: class 1 everywhere, class 2 (the 'ego') at pixel (4, 4), uniform flow."""
    decoders = FutureDecoders(4, num_classes=3, channels=(4, 4, 4), output_size=(8, 8))
    PresentAnchoredDecoders.zero_corrections(decoders, warp=True)
    decoders.flow.head.bias.data = torch.tensor(flow_xy)
    logits = torch.full((3, 8, 8), -10.0)
    logits[1] = 10.0
    logits[1, 4, 4], logits[2, 4, 4] = -10.0, 10.0
    encoder = PerceptionEncoder(stage_channels=(4,), out_channels=4, motion=False)
    depth = torch.arange(1.0, 9.0).expand(1, 8, 8).clone()  # 1 m at column 0 .. 8 m at column 7
    return PresentAnchoredDecoders(decoders.eval(), _FixedHeads(logits, depth), encoder, present_index=0,
                                   warp=True, pinned_class=pinned_class, pin_segmentation=pin_segmentation, **options)


def test_pinned_class_stays_where_it_is_while_the_scene_moves():
    g, pixels = torch.zeros(1, 3, 4, 2, 2), torch.zeros(1, 1, 3, 8, 8)
    labels = _anchored(pinned_class=2)(g, pixels)[0].argmax(-3)  # [1, 3, 8, 8]
    assert (labels[0, :, 4, 4] == 2).all()
    free = _anchored(pinned_class=None)(g, pixels)[0].argmax(-3)
    assert free[0, 0, 4, 5] == 2 and free[0, 2, 4, 7] == 2  # unpinned, the ego drifts one pixel a step


def test_pinned_class_leaves_no_trail_only_with_pin_segmentation():
    g, pixels = torch.zeros(1, 3, 4, 2, 2), torch.zeros(1, 1, 3, 8, 8)
    # The pixel right of the ego samples from inside its footprint: without pin_segmentation it turns into the ego.
    trailing = _anchored(pinned_class=2)(g, pixels)[0].argmax(-3)
    assert trailing[0, 0, 4, 5] == 2
    path = _anchored(pinned_class=2, pin_segmentation=True)
    pinned = path(g, pixels)[0]  # [1, 3, K, 8, 8]
    labels = pinned.argmax(-3)
    assert (labels[0, :, 4, 4] == 2).all() and (labels == 2).sum() == 3  # the ego's pixel, once per frame
    assert (pinned[0, :, 2] == path.present_heads.logits[2]).all()  # its logit is the present's
    assert (labels[0, :, 4, 5] != 2).all()  # what was under the ego is unknown, but it is not the ego


def test_pin_footprint_keeps_every_logit_of_the_pinned_pixels_through_the_correction():
    g, pixels = torch.zeros(1, 3, 4, 2, 2), torch.zeros(1, 1, 3, 8, 8)
    paths = {name: _anchored(pinned_class=2, pin_segmentation=True, **options)
             for name, options in (("logit", {}), ("footprint", {"pin_footprint": True}))}
    for path in paths.values():  # a correction that votes for class 1 everywhere, the ego's pixel too
        path.decoders.segmentation.head.bias.data = torch.tensor([0.0, 30.0, 0.0])
    logit_only = paths["logit"](g, pixels)[0]
    footprint = paths["footprint"](g, pixels)[0]  # [1, 3, K, 8, 8]
    assert (logit_only.argmax(-3)[0, :, 4, 4] == 1).all()  # the correction wins over the pinned logit
    present = paths["footprint"].present_heads.logits
    torch.testing.assert_close(footprint[0, :, :, 4, 4], present[:, 4, 4].expand(3, 3))  # the present's, exactly
    assert (footprint.argmax(-3)[0, :, 4, 4] == 2).all() and (footprint.argmax(-3) == 2).sum() == 3
    torch.testing.assert_close(footprint[0, :, :, 0, 0], logit_only[0, :, :, 0, 0])  # elsewhere unchanged
    with pytest.raises(ValueError, match="decoder.pinned_class too"):
        _config("warp", pin_footprint=True)


def test_pin_argmax_gives_the_pinned_class_exactly_its_present_pixels():
    g, pixels = torch.zeros(1, 3, 4, 2, 2), torch.zeros(1, 1, 3, 8, 8)
    pins = {"pin_segmentation": True, "pin_footprint": True}
    soft, hard = _anchored(pinned_class=2, **pins), _anchored(pinned_class=2, pin_argmax=True, **pins)
    for path in (soft, hard):
        path.present_heads.logits[2, 4, 5] = 5.0  # beside the ego the present is unsure: road 10, ego 5
        path.decoders.segmentation.head.bias.data = torch.tensor([0.0, -30.0, 0.0])  # the correction votes road down
    present = hard.present_heads.logits
    halo = soft.eval()(g, pixels)[0].argmax(-3)  # [1, 3, 8, 8]
    assert (halo[0, :, 4, 5] == 2).all()  # the soft pins let the ego grow onto the pixel beside it
    logits = hard.eval()(g, pixels)[0]
    labels = logits.argmax(-3)
    assert (labels[0, :, 4, 4] == 2).all() and (labels == 2).sum() == 3  # its present pixel, once per frame
    torch.testing.assert_close(logits[0, :, :, 4, 4], present[:, 4, 4].expand(3, 3))  # the present's logits there
    others = torch.cat([logits[0, :, :2], logits[0, :, 3:]], dim=1).amax(1)
    torch.testing.assert_close(logits[0, :, 2, 4, 5], others[:, 4, 5] - hard.SUPPRESSION)
    assert torch.equal(hard.train()(g, pixels)[0], logits)  # the same in training
    with pytest.raises(ValueError, match="pin_argmax=True gives the pinned class"):
        _config("warp", pin_argmax=True)


def test_without_warp_depth_the_depth_stays_in_place_while_the_segmentation_moves():
    g, pixels = torch.zeros(1, 3, 4, 2, 2), torch.zeros(1, 1, 3, 8, 8)
    moved_logits, moved_depth, *_ = _anchored(pinned_class=None)(g, pixels)
    kept_logits, kept_depth, *_ = _anchored(pinned_class=None, warp_depth=False)(g, pixels)
    # one pixel to the right per step: column c of frame 1 reads column c - 2 (the border repeated), c + 1 metres
    torch.testing.assert_close(moved_depth[0, 1, 0, 4], (torch.arange(8.0) - 2).clamp_min(0) + 1)
    torch.testing.assert_close(kept_depth[0, :, 0], torch.arange(1.0, 9.0).expand(3, 8, 8))
    torch.testing.assert_close(kept_logits, moved_logits)  # the segmentation moves as before
    with pytest.raises(ValueError, match="warp_depth=False keeps the warp's depth in place"):
        _config("repeat", warp_depth=False)


def test_without_the_learned_flow_the_present_stays_on_the_observed_flow():
    g, pixels = torch.zeros(1, 3, 4, 2, 2), torch.zeros(1, 1, 3, 8, 8)
    logits, depth, flow = _anchored(pinned_class=None, learned_flow=False)(g, pixels)  # decoded flow: 1 px right
    assert torch.equal(flow, torch.zeros_like(flow))  # no observed flow in this path: nothing moves
    present = _anchored(pinned_class=None)(g, pixels)[0][:, :1]  # the first frame, moved one pixel
    assert torch.equal(logits[:, 1:], logits[:, :1].expand(-1, 2, -1, -1, -1)) and not torch.equal(logits[:, :1], present)
    with pytest.raises(ValueError, match="learned_flow=False keeps the warp's observed flow alone"):
        _config("repeat", learned_flow=False)


def test_pin_segmentation_needs_a_pinned_class():
    with pytest.raises(ValueError, match="decoder.pinned_class too"):
        _config("warp", pin_segmentation=True)
    with pytest.raises(ValueError, match="pass pinned_class too"):
        _anchored(pinned_class=None, pin_segmentation=True)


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


def _trained_looking(model):
    """Random weights in the zero-initialised heads, so the warp and the corrections do something (the rigid
    motion kept small: a random angle would swing the image corners by pixels)."""
    with torch.no_grad():
        for part, scale in (("decoders", 0.1), ("rigid_flow", 0.005)):
            for p in model.parts[part].parameters():
                p.add_(scale * torch.randn_like(p))
    return model


def test_world_model_env_imagines_what_the_model_predicts():
    from torchrl.envs.utils import check_env_specs

    from pfp_rl.envs.world_model import PFPWorldModelEnv

    torch.manual_seed(0)
    cfg = _config("warp", pinned_class=4, rigid_flow=True, present_flow=True).replace(
        future={"action_conditioning": True})
    model = _trained_looking(build_model(cfg)).eval()
    batch = random_batch(cfg, 2)
    batch.set(keys.LATENT, torch.randn(2, cfg.distribution.latent_dim))
    t, n_f = cfg.data.present_index, cfg.data.future_frames
    direct = model(batch.clone())
    context = TensorDict({keys.PIXELS: batch.get(keys.PIXELS)[:, : cfg.data.past_frames],
                          keys.LATENT: batch.get(keys.LATENT)}, batch_size=[2])
    env = PFPWorldModelEnv(model)
    check_env_specs(PFPWorldModelEnv(model, context=context[0]))
    state = env.reset(context)
    actions = batch.get(keys.ACTION)[:, t : t + n_f]
    step = {"i": 0}

    def policy(td):
        td.set(keys.ACTION, actions[:, step["i"]])
        step["i"] += 1
        return td

    out = env.rollout(n_f, policy=policy, tensordict=state, auto_reset=False, break_when_any_done=False)
    # The env decodes one frame per call and the model all at once: oneDNN's convolutions differ by ~1e-4.
    for key in (keys.PRED_SEGMENTATION, keys.PRED_DEPTH, keys.PRED_FLOW):
        torch.testing.assert_close(out["next", key], direct.get(key), atol=1e-3, rtol=1e-3)


def test_unknown_present_path_is_refused():
    with pytest.raises(ValueError, match="Unknown decoder.present_path 'skip'"):
        _config("skip")


def test_the_paper_model_is_unchanged_by_the_option():
    cfg = PFPConfig.preset("debug")
    assert cfg.decoder.present_path == "none"
    model = build_model(cfg)
    assert "present_heads" not in model.parts
    assert model.parts["decoders"].segmentation.head.weight.abs().sum() > 0  # not zeroed


def test_rigid_flow_field_translation_and_rotation():
    shift = rigid_flow_field(torch.tensor([0.0, 2.0, -1.0]), (4, 6))
    assert torch.equal(shift[0], torch.full((4, 6), 2.0)) and torch.equal(shift[1], torch.full((4, 6), -1.0))
    quarter = rigid_flow_field(torch.tensor([math.pi / 2, 0.0, 0.0]), (3, 3))
    # about the centre pixel (1, 1): the pixel right of it (column 2, row 1) goes below it (column 1, row 2)
    torch.testing.assert_close(quarter[:, 1, 2], torch.tensor([-1.0, 1.0]))
    torch.testing.assert_close(quarter[:, 1, 1], torch.zeros(2))


def test_rigid_flow_fits_the_static_scene_of_real_labels(tmp_path):
    # The premise of the rigid head: in the ego's view the static world moves rigidly. Fit (angle, dx, dy)
    # to the road pixels' flow labels of a real turning episode by least squares; the fit leaves < 0.1 px.
    from pfp_rl.data.dataset import collect_expert_data, load_expert_data
    from pfp_rl.envs.bev import ROAD

    collect_expert_data(tmp_path / "d", "intersection", 1, seed=1, image_size=(32, 32), duration=4, progress=False)
    buffer, _ = load_expert_data(tmp_path / "d")
    frames = buffer[:]
    road = (frames.get(keys.SEGMENTATION) == ROAD) & frames.get(keys.FLOW_VALID)[:, 0]
    residuals = []
    for i in range(len(frames) - 1):
        flow = frames.get(keys.FLOW)[i]
        rows, cols = torch.nonzero(road[i], as_tuple=True)
        x, y = cols.double() - 15.5, rows.double() - 15.5
        # small-angle linearisation: fx = -a*y + dx, fy = a*x + dy, then the exact field from the solution
        design = torch.cat([torch.stack([-y, torch.ones_like(x), torch.zeros_like(x)], 1),
                            torch.stack([x, torch.zeros_like(x), torch.ones_like(x)], 1)])
        target = torch.cat([flow[0, rows, cols], flow[1, rows, cols]]).double()
        motion = torch.linalg.lstsq(design, target[:, None]).solution[:, 0]
        field = rigid_flow_field(motion.float(), (32, 32))[:, rows, cols]
        residuals.append((field - flow[:, rows, cols]).norm(dim=0).mean())
    assert max(residuals) < 0.1, residuals


def test_a_rigid_flow_model_also_starts_at_the_present_frame():
    cfg = _config("warp", pinned_class=4, rigid_flow=True)
    model = build_model(cfg).eval()
    assert "rigid_flow" in model.parts
    out = model(random_batch(cfg, 2, frames=cfg.data.past_frames))
    assert torch.equal(out.get(keys.PRED_FLOW), torch.zeros_like(out.get(keys.PRED_FLOW)))
    with pytest.raises(ValueError, match="rigid_flow=True needs decoder.present_path='warp'"):
        _config("repeat", rigid_flow=True)


def test_present_heads_on_a_finer_stage_read_its_features():
    cfg = _config("warp", present_stage=0)
    model = build_model(cfg)
    encoder = model.parts["perception"]
    features = encoder.encode_frames(torch.zeros(2, 3, 32, 32, dtype=torch.uint8), stage=0)
    assert features.shape == (2, cfg.perception.stage_channels[0], 16, 16)
    assert model.parts["present_heads"].segmentation.up1[0].in_channels == cfg.perception.stage_channels[0]
    with pytest.raises(ValueError, match=r"decoder.present_stage must be -1 .* in \[0, 1\], got 2"):
        _config("warp", present_stage=2)


def test_with_present_flow_every_future_frame_starts_at_the_observed_flow():
    cfg = _config("warp", present_flow=True)
    model = build_model(cfg).eval()
    batch = random_batch(cfg, 2, frames=cfg.data.past_frames)
    out = model(batch.clone())
    anchored = PresentAnchoredDecoders(model.parts["decoders"], model.parts["present_heads"], model.parts["perception"],
                                       present_index=cfg.data.present_index, warp=True,
                                       present_flow=model.parts["present_flow"])
    observed = anchored.observed_flow(batch.get(keys.PIXELS))
    assert observed.abs().sum() > 0
    torch.testing.assert_close(out.get(keys.PRED_FLOW), observed[:, None].expand_as(out.get(keys.PRED_FLOW)))


def test_present_flow_is_pretrained_on_frame_pairs_and_frozen():
    from pfp_rl.training.pretrain import observed_flow_epe, pretrain_perception

    cfg = _config("warp", present_flow=True)
    model = build_model(cfg)
    before = [p.clone() for p in model.parts["present_flow"].parameters()]
    held_out = [random_batch(cfg, 2, seed=123)]
    losses = pretrain_perception(model, lambda: random_batch(cfg, 2, seed=int(torch.randint(0, 100, ()))), steps=2,
                                 eval_batches=held_out)
    assert "pretrain_flow" in losses and losses["pretrain_flow_epe"] == pytest.approx(observed_flow_epe(model, held_out))
    after = list(model.parts["present_flow"].parameters())
    assert any(not torch.equal(a, b) for a, b in zip(before, after))
    assert all(not p.requires_grad for p in after)
    with pytest.raises(ValueError, match="present_flow=True needs decoder.present_path='warp'"):
        _config("repeat", present_flow=True)


def test_torchrl_cem_plans_in_a_present_path_world_model():
    from torchrl.modules import CEMPlanner

    from pfp_rl.envs.world_model import PFPWorldModelEnv

    torch.manual_seed(0)
    cfg = _config("warp", pinned_class=4, rigid_flow=True).replace(future={"action_conditioning": True})
    model = _trained_looking(build_model(cfg)).eval()
    context = TensorDict({keys.PIXELS: random_batch(cfg, 1, frames=cfg.data.past_frames).get(keys.PIXELS)[0]}, [])
    env = PFPWorldModelEnv(model, context=context)
    planner = CEMPlanner(env, planning_horizon=3, optim_steps=2, num_candidates=6, top_k=2)
    action = planner(env.reset()).get(keys.ACTION)
    assert action.shape == (2,) and action.abs().max() <= 1.0
