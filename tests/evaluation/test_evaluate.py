"""Evaluation tables: the Repeat-frame baseline, sample / mean / best-of-N variants, any config."""
from __future__ import annotations

import json
import math

import pytest
import torch

from pfp_rl import keys
from pfp_rl.config import PFPConfig
from pfp_rl.data.synthetic import random_batch
from pfp_rl.evaluation.evaluate import evaluate, format_markdown, repeat_frame, write_report
from pfp_rl.models import build_model

CFG = PFPConfig.preset("debug")


def _batches(n=2, b=2):
    return [random_batch(CFG, b, seed=s) for s in range(n)]


def test_repeat_frame_repeats_the_present_labels():
    batch = random_batch(CFG, 2)
    t, n_f = CFG.data.present_index, CFG.data.future_frames
    rep = repeat_frame(batch, present_index=t, future_frames=n_f)
    assert rep["segmentation"].shape == (2, n_f, *CFG.data.image_size)
    assert rep["flow"].shape == (2, n_f, 2, *CFG.data.image_size)
    for i in range(n_f):
        assert torch.equal(rep["segmentation"][:, i], batch[keys.SEGMENTATION][:, t])
        assert torch.equal(rep["flow"][:, i], batch[keys.FLOW][:, t])
        valid = batch[keys.DEPTH_VALID][:, t]
        assert torch.equal(rep["depth"][:, i][valid], batch[keys.DEPTH][:, t][valid])
    assert (rep["depth"] > 0).all()


def test_repeat_frame_is_perfect_on_a_still_scene():
    batch = random_batch(CFG, 2)
    for key in (keys.SEGMENTATION, keys.DEPTH, keys.FLOW):
        value = batch[key]
        batch[key] = value[:, :1].expand_as(value).clone()
    batch[keys.DEPTH_VALID] = torch.ones_like(batch[keys.DEPTH_VALID])
    report = evaluate(build_model(CFG), [batch], num_samples=2)
    base = report["perception"]["repeat_frame"]["mean"]
    assert base["segmentation"] == pytest.approx(1.0)
    assert base["depth"] == pytest.approx(0.0, abs=1e-3) and base["flow"] == pytest.approx(0.0)
    assert math.isnan(base["m_perception"])  # a perfect baseline leaves no relative change defined


def test_report_has_every_table_per_horizon():
    torch.manual_seed(0)
    report = evaluate(build_model(CFG), _batches(), num_samples=3)
    n_f = CFG.data.future_frames
    assert report["sequences"] == 4 and report["horizons"] == list(range(1, n_f + 1))
    assert report["methods"] == ["repeat_frame", "constant_motion", "warp_true_flow", "sample", "mean_latent",
                                 "best_of_3"]
    for scores in report["perception"].values():
        for task in ("segmentation", "depth", "flow", "m_perception", "m_perception_vs_constant_motion"):
            assert len(scores[task]) == n_f
        assert set(scores["mean"]) == {"segmentation", "depth", "flow", "m_perception", "m_perception_vs_constant_motion"}
    assert report["perception"]["repeat_frame"]["m_perception"] == [0.0] * n_f
    assert report["perception"]["constant_motion"]["m_perception_vs_constant_motion"] == [0.0] * n_f
    assert all(len(report["diversity"][t]) == n_f for t in ("segmentation", "depth", "flow"))
    assert len(report["control"]["speed"]) == CFG.data.control_horizon
    assert report["present_entropy"]["mean"] > 0
    # Best of N picks, per sequence, the sample closest over the future: never worse than sample 1.
    best, first = report["perception"]["best_of_3"]["mean"], report["perception"]["sample"]["mean"]
    assert best["depth"] <= first["depth"] + 1e-6 and best["flow"] <= first["flow"] + 1e-6


def _translating(batch, step=(1.0, 0.0)):
    """Every frame the present frame's labels shifted by ``step`` px per frame; flow labels = ``step``."""
    seg = batch[keys.SEGMENTATION][:, CFG.data.present_index].clone()
    t = CFG.data.present_index
    frames = [torch.roll(seg, shifts=(int(step[1]) * (i - t), int(step[0]) * (i - t)), dims=(-2, -1))
              for i in range(batch[keys.SEGMENTATION].shape[1])]
    batch[keys.SEGMENTATION] = torch.stack(frames, 1)
    batch[keys.FLOW] = torch.tensor(step).view(1, 1, 2, 1, 1).expand_as(batch[keys.FLOW]).clone()
    batch[keys.FLOW_VALID] = torch.ones_like(batch[keys.FLOW_VALID])
    return batch


def test_constant_motion_equals_repeat_frame_on_a_still_scene():
    batch = random_batch(CFG, 2)
    for key in (keys.SEGMENTATION, keys.DEPTH, keys.DEPTH_VALID):
        batch[key] = batch[key][:, :1].expand_as(batch[key]).clone()
    batch[keys.FLOW] = torch.zeros_like(batch[keys.FLOW])
    perception = evaluate(build_model(CFG), [batch], num_samples=2)["perception"]
    for task in ("segmentation", "depth", "flow"):
        assert perception["constant_motion"][task] == perception["repeat_frame"][task], task


def test_constant_motion_beats_repeat_frame_on_a_translating_scene():
    batch = _translating(random_batch(CFG, 2))
    future = slice(CFG.data.present_index + 1, None)
    batch[keys.FLOW][:, future] += 0.05 * torch.randn_like(batch[keys.FLOW][:, future])  # so no EPE is exactly 0
    report = evaluate(build_model(CFG), [batch], num_samples=2)
    motion, repeat = report["perception"]["constant_motion"], report["perception"]["repeat_frame"]
    oracle = report["perception"]["warp_true_flow"]
    assert all(m > r + 0.2 for m, r in zip(motion["segmentation"], repeat["segmentation"]))
    assert all(o > r + 0.2 for o, r in zip(oracle["segmentation"], repeat["segmentation"]))
    # against constant motion, Repeat frame loses: its M_perception vs constant motion is negative
    assert repeat["mean"]["m_perception_vs_constant_motion"] < 0 < motion["mean"]["m_perception"]


def test_a_single_past_frame_has_no_constant_motion_row():
    cfg = CFG.replace(data={"past_frames": 1})
    report = evaluate(build_model(cfg), [random_batch(cfg, 2)], num_samples=2)
    assert "constant_motion" not in report["methods"] and "warp_true_flow" in report["methods"]
    assert "m_perception_vs_constant_motion" not in report["perception"]["sample"]["mean"]
    assert "| – |" in format_markdown(report)


@pytest.mark.parametrize("change", [{"distribution": {"probabilistic": False}}, {"dynamics": {"model": "static"}}])
def test_any_config_evaluates(change):
    cfg = CFG.replace(**change)
    report = evaluate(build_model(cfg), [random_batch(cfg, 2)], num_samples=2)
    if not cfg.distribution.probabilistic:
        assert report["present_entropy"] is None
        mean, sample = report["perception"]["mean_latent"]["mean"], report["perception"]["sample"]["mean"]
        assert mean == sample  # no latent: every variant is the same prediction


def test_markdown_and_json_are_written(tmp_path):
    report = evaluate(build_model(CFG), _batches(1), num_samples=2)
    md, js = write_report(report, tmp_path / "eval")
    text = md.read_text()
    for heading in ("Table 1", "Table 2", "Table 4", "Repeat frame", "Ours (mean latent)", "Ours (best of 2)",
                    "Constant motion", "oracle, uses future labels", "M_perception vs constant motion"):
        assert heading in text
    assert json.loads(js.read_text())["num_samples"] == 2
    assert "per horizon" not in format_markdown(report, per_horizon=False)


def test_bad_input_is_a_clear_error():
    model = build_model(CFG)
    with pytest.raises(ValueError, match="num_samples must be >= 2"):
        evaluate(model, _batches(1), num_samples=1)
    with pytest.raises(ValueError, match="S >= 7"):
        evaluate(model, [random_batch(CFG, 2, frames=5)], num_samples=2)
    with pytest.raises(ValueError, match="got no batches"):
        evaluate(model, [], num_samples=2)


def test_repeat_frame_fills_invalid_depth_with_the_median_valid_depth():
    batch = random_batch(CFG, 2)
    t, n_f = CFG.data.present_index, CFG.data.future_frames
    depth = torch.arange(1.0, 1.0 + math.prod(CFG.data.image_size)).view(1, 1, *CFG.data.image_size)
    batch[keys.DEPTH][:, t] = depth
    valid = torch.zeros_like(batch[keys.DEPTH_VALID][:, t])
    valid[0, 0, 0, :3] = True  # image 0: depths 1, 2, 3 valid -> median 2; image 1: none valid -> 1 m
    batch[keys.DEPTH_VALID][:, t] = valid
    rep = repeat_frame(batch, present_index=t, future_frames=n_f)["depth"][:, 0, 0]
    assert rep[0, 0, :3].tolist() == [1.0, 2.0, 3.0] and (rep[0].flatten()[3:] == 2.0).all()
    assert (rep[1] == 1.0).all()


def test_the_same_seed_gives_the_same_report_and_leaves_the_global_rng_alone(tiny_intersection, tmp_path):
    # issue 16's behaviour check found it: the latent samples were drawn unseeded, so `pfp-rl eval --seed`
    # gave other one-sample numbers on every run
    from pfp_rl.evaluation.evaluate import evaluate_checkpoint
    from pfp_rl.training.checkpoint import save_checkpoint

    torch.manual_seed(0)
    checkpoint = save_checkpoint(tmp_path / "model.pt", model=build_model(CFG), rng=False)
    state = torch.get_rng_state()
    first, second = (evaluate_checkpoint(checkpoint, tiny_intersection, sequences=4, batch_size=2, num_samples=2, seed=5)
                     for _ in range(2))
    assert torch.equal(torch.get_rng_state(), state)
    assert json.dumps(first, sort_keys=True) == json.dumps(second, sort_keys=True)
    other = evaluate_checkpoint(checkpoint, tiny_intersection, sequences=4, batch_size=2, num_samples=2, seed=6)
    assert other["perception"]["sample"] != first["perception"]["sample"]


@pytest.mark.parametrize("controls, says", [(None, "reads images only"), ("last", "applied over the last frame"),
                                            ("next", "conditioned on the ego's next control")])
def test_the_report_says_which_controls_the_model_reads(controls, says):
    odometry = {} if controls is None else {"present_path": "warp", "pinned_class": 4, "odometry": True,
                                            "odometry_controls": controls}
    cfg = CFG.replace(decoder=odometry)
    report = evaluate(build_model(cfg), [random_batch(cfg, 2)], num_samples=2)
    assert report["odometry_controls"] == controls and says in format_markdown(report)


def test_the_report_says_how_far_the_familiarity_gate_lets_the_forecast_apply():
    cfg = CFG.replace(decoder={"present_path": "warp", "pinned_class": 4, "odometry": True,
                               "odometry_controls": "predicted"})
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    batches = [random_batch(cfg, 2, seed=s) for s in range(2)]
    assert evaluate(model, batches, num_samples=2)["ego_forecast"]["familiarity"] is None  # not fitted: no gate
    gate = model.parts["ego_controls"].familiarity
    gate.fit(torch.randn(64, cfg.dynamics.out_channels, 8, 8) * 1e-3)  # windows unlike these: closed on all
    report = evaluate(model, batches, num_samples=2)
    assert report["ego_forecast"]["familiarity"] == {"mean": 0.0, "open": 0.0, "closed": 1.0}
    assert "in full on 0% of the windows, not at all (the last controls) on 100%" in format_markdown(report)
    gate.full_below.fill_(1e12)
    gate.none_above.fill_(2e12)  # every window familiar
    assert evaluate(model, batches, num_samples=2)["ego_forecast"]["familiarity"]["open"] == 1.0
