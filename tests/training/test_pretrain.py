"""Perception pre-training (issue 11): long enough to see every class, the model's own heads kept."""
from __future__ import annotations

import copy
import math

import pytest
import torch

from pfp_rl import keys
from pfp_rl.config import PFPConfig
from pfp_rl.data.sampling import SequenceSampler
from pfp_rl.data.sources import fixed_batches, open_datasets
from pfp_rl.data.synthetic import random_batch
from pfp_rl.envs.bev import CLASSES
from pfp_rl.models import build_model
from pfp_rl.training.pretrain import pretrain_perception, single_frame_iou


def test_regression_pretraining_reaches_every_class_of_a_tiny_intersection(tiny_intersection):
    # 300 steps (the old cpu preset) left the vehicle and ego IoU at exactly 0 and froze it so.
    cfg = PFPConfig.preset("debug").replace(decoder={"present_path": "repeat"})
    datasets = open_datasets([tiny_intersection], cfg)
    torch.manual_seed(0)
    sample = SequenceSampler(datasets, sequence_length=cfg.data.sequence_length, batch_size=4,
                             present_index=cfg.data.present_index, balanced=False)
    model = build_model(cfg)
    frames = fixed_batches(datasets, cfg, sequences=8, batch_size=8)
    curve = []
    pretrain_perception(model, sample, steps=1200, lr=3e-3, eval_batches=frames, eval_every=400,
                        callback=lambda step, losses: curve.append(losses.get("pretrain_miou")))
    per_class, mean = single_frame_iou(model, model.parts["present_heads"], frames)
    present = {name: float(v) for name, v in zip(CLASSES, per_class) if not math.isnan(float(v))}
    assert {"road", "lane_marking", "vehicle", "ego"} <= set(present), present
    assert min(present.values()) > 0.05, present
    reported = [m for m in curve if m is not None]
    assert len(reported) == 3 and reported[-1] == pytest.approx(float(mean))
    # frozen with the model: the heads are the model's own and no longer train
    assert all(not p.requires_grad for p in model.parts["present_heads"].parameters())
    assert all(not p.requires_grad for p in model.parts["perception"].semantic.parameters())


def test_the_odometry_calibration_on_real_frames_finds_the_frame_rate_over_the_pixel_size(tiny_intersection):
    # forward motion of v m/s for 1/5 s is v / 5 / (m per px) pixels of scrolling, here 32 px over the view
    from pfp_rl.data.dataset import load_expert_data
    from pfp_rl.training.calibrate import calibrate_odometry

    cfg = PFPConfig.preset("debug").replace(decoder={"present_path": "warp", "pinned_class": 4, "odometry": True})
    datasets = open_datasets([tiny_intersection], cfg)
    manifest = load_expert_data(tiny_intersection)[1]
    torch.manual_seed(0)
    sample = SequenceSampler(datasets, sequence_length=cfg.data.sequence_length, batch_size=8,
                             present_index=cfg.data.present_index, balanced=False)
    model = build_model(cfg)
    error = calibrate_odometry(model.parts["odometry"], sample, controls_index=cfg.data.present_index, batches=4)
    forward = model.parts["odometry"].motion.weight[2, 0].item()
    expected = 1 / manifest["frame_rate"] / manifest["metres_per_pixel"]
    assert forward == pytest.approx(expected, rel=0.1), (forward, expected)
    assert error < 0.5


def test_the_calibration_pairs_each_frames_controls_with_the_flow_they_produce(tiny_intersection):
    # frame c holds the speed and steering applied from c to c+1, and a sampled frame's flow is the one that
    # leads to it: frame c's controls produce frame c+1's flow. Whichever frame the model reads (t: "next",
    # t-1: "last"), the fit is that physical map; paired with the flow into their own frame (the motion
    # before they were applied) the same controls fit worse.
    from pfp_rl.data.dataset import load_expert_data
    from pfp_rl.training.calibrate import calibrate_odometry

    cfg = PFPConfig.preset("debug").replace(decoder={"present_path": "warp", "pinned_class": 4, "odometry": True})
    manifest = load_expert_data(tiny_intersection)[1]
    t = cfg.data.present_index

    def fit(frame, *, lagged=False):
        torch.manual_seed(0)
        sample = SequenceSampler(open_datasets([tiny_intersection], cfg), sequence_length=cfg.data.sequence_length,
                                 batch_size=8, present_index=t, balanced=False)

        def one_frame_late():  # frame s's flow label replaced by frame s-1's
            batch = sample()
            for key in (keys.FLOW, keys.FLOW_VALID):
                batch.set(key, batch.get(key).roll(1, dims=1))
            return batch

        odometry = build_model(cfg).parts["odometry"]
        error = calibrate_odometry(odometry, one_frame_late if lagged else sample, controls_index=frame, batches=4)
        return error, odometry.motion.weight[2, 0].item()

    expected = 1 / manifest["frame_rate"] / manifest["metres_per_pixel"]
    (next_error, next_forward), (last_error, last_forward) = fit(t), fit(t - 1)
    assert next_forward == pytest.approx(expected, rel=0.1) and last_forward == pytest.approx(expected, rel=0.1)
    assert max(next_error, last_error) < fit(t, lagged=True)[0]


@pytest.mark.parametrize("keep_best, kept_step", [(True, 2), (False, 4)])
def test_keep_best_ends_with_the_parts_of_the_best_held_out_miou(monkeypatch, keep_best, kept_step):
    import pfp_rl.training.pretrain as pretrain

    cfg = PFPConfig.preset("debug")
    model = build_model(cfg)
    scripted = iter([0.5, 0.9, 0.3, 0.9])  # the best at step 2; step 4 equals it and is not kept
    monkeypatch.setattr(pretrain, "single_frame_iou", lambda *args, **kwargs: (None, next(scripted)))
    states = {}

    def remember(step, losses):
        states[step] = copy.deepcopy(model.parts["perception"].semantic.state_dict())

    losses = pretrain_perception(model, lambda: random_batch(cfg, 2, seed=int(torch.randint(0, 100, ()))), steps=4,
                                 lr=1e-2, eval_batches=[random_batch(cfg, 2)], eval_every=1, keep_best=keep_best,
                                 callback=remember)
    final = model.parts["perception"].semantic.state_dict()
    assert all(torch.equal(final[k], states[kept_step][k]) for k in final)
    assert not all(torch.equal(states[2][k], states[4][k]) for k in final)  # the steps did move the weights
    kept = (losses.get("pretrain_kept_step"), losses.get("pretrain_kept_miou"))
    assert kept == ((2.0, 0.9) if keep_best else (None, None))
