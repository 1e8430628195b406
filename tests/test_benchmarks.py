"""Smoke runs of the benchmarks (issue 7) and the batched-futures API they measure. No timing asserts."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from pfp_rl import keys
from pfp_rl.config import PFPConfig
from pfp_rl.data.synthetic import random_batch
from pfp_rl.models import build_model

ROOT = Path(__file__).resolve().parent.parent
OURS = ("train_step", "sampled_futures", "world_model_rollout", "decision_latency", "collection_speed")


@pytest.fixture(scope="module")
def quick_results(tmp_path_factory) -> Path:
    """All our benchmarks, --quick on debug, in one subprocess (one interpreter start and torchrl import)."""
    out = tmp_path_factory.mktemp("bench")
    _run_benchmark("run_all.py", "--out-dir", str(out), "--only", *OURS)
    return out


def _run_benchmark(script: str, *args: str) -> None:
    """``benchmarks/SCRIPT --quick --preset debug ARGS`` in a subprocess, one thread; it must exit 0."""
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / script), "--quick", "--preset", "debug", *args],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
        env={**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")},
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]


def _load(out: Path, name: str) -> dict:
    payload = json.loads((out / f"{name}.json").read_text())
    assert payload["benchmark"] == name
    assert {"command", "args", "machine", "time", "results"} <= set(payload)
    assert payload["args"]["quick"] is True and payload["args"]["preset"] == "debug"
    return payload["results"]


@pytest.mark.slow
def test_train_step_json(quick_results):
    r = _load(quick_results, "train_step")
    for field in ("flops_per_step", "train_step_sequences_per_s", "train_step_of_conv_peak",
                  "train_step_of_matmul_peak", "conv_peak_flop_per_s", "matmul_peak_flop_per_s", "conv_peak_shape"):
        assert field in r, field
    assert r["flops_per_step"] > 0 and r["train_step_of_conv_peak"] > 0
    assert {"median", "q25", "q75", "repeats"} <= set(r["timings"]["train_step"])


@pytest.mark.slow
def test_quartiles_stay_inside_the_samples(quick_results):
    # Regression: statistics.quantiles' default method extrapolated negative times from 2 repeats.
    for name in OURS:
        text = (quick_results / f"{name}.json").read_text()
        timings = [t for t in _walk(json.loads(text)) if isinstance(t, dict) and "q25" in t]
        assert timings, name
        for t in timings:
            assert t["minimum"] <= t["q25"] <= t["median"] <= t["q75"], (name, t)


def _walk(value):
    yield value
    children = value.values() if isinstance(value, dict) else value if isinstance(value, list) else ()
    for child in children:
        yield from _walk(child)


@pytest.mark.slow
def test_sampled_futures_json(quick_results):
    r = _load(quick_results, "sampled_futures")
    assert r["ks"] == [1, 4]
    for k in ("1", "4"):
        per = r["per_k"][k]
        assert set(per["timings"]) == {"loop", "batched", "sample_futures"}
        assert per["sample_futures_speedup"] > 0
        share = r["context_share"]
        assert per["shared_context_bound"] == pytest.approx(int(k) / (share + int(k) * (1 - share)))
        assert per["roofline_bound"] > 0
    assert 0 < r["context_share"] < 1.5  # context <= one whole call, give or take timing noise
    assert r["future_flops"] > 0 and r["peak_flop_per_s"] > 0
    assert "goal_met" in r


@pytest.mark.slow
def test_world_model_rollout_json(quick_results):
    r = _load(quick_results, "world_model_rollout")
    assert r["horizon"] == 3
    for batch in ("1", "4"):
        per = r["per_batch"][batch]
        assert set(per["timings"]) == {"pfp_env", "pfp_direct", "pfp_env_planner", "pfp_direct_planner",
                                       "dreamer_env", "dreamer_direct"}
        assert per["pfp_env_overhead"] > 0 and per["dreamer_env_overhead"] > 0 and per["pfp_planner_env_overhead"] > 0
        assert per["flops_per_step"]["pfp_env_planner"] < per["flops_per_step"]["pfp_env"]  # no depth head
        assert per["flops_per_step"]["pfp_env"] > 0 and per["flops_per_step"]["dreamer_env"] > 0
    assert r["parameters"]["dreamer_per_step_modules"] > 0


@pytest.mark.slow
def test_decision_latency_json(quick_results):
    r = _load(quick_results, "decision_latency")
    assert set(r["latency_s"]) == {"imitation", "planning_cem", "planning_cem_large", "env_step"}
    assert r["large_planner"]["num_candidates"] > r["planner"]["num_candidates"]
    assert r["budget_s"] == pytest.approx(1 / r["policy_frequency_hz"])
    assert r["planner"]["planner"] == "cem"


@pytest.mark.slow
def test_decision_latency_times_the_shipped_policies(tmp_path):
    """--shipped times what pfp-rl drive runs with its defaults on the shipped checkpoints, at their image size."""
    _run_benchmark("decision_latency.py", "--shipped", "--scenario", "intersection", "--out",
                   str(tmp_path / "decision_latency.json"))
    r = _load(tmp_path, "decision_latency")
    assert set(r["latency_s"]) == {"imitation_shipped", "planning_shipped", "env_step"}
    assert r["shipped"] is True and r["preset"] is None
    # the planner runs the prior's own decision and more: it cannot be faster than the prior alone
    assert r["latency_s"]["planning_shipped"] > r["latency_s"]["imitation_shipped"] > 0


@pytest.mark.slow
def test_collection_speed_json(quick_results):
    r = _load(quick_results, "collection_speed")
    per = r["per_scenario"]["highway"]
    assert set(per["frames_per_s"]) == {"plain", "labels"} and min(per["frames_per_s"].values()) > 0
    assert per["frames_per_call"]["labels"] >= r["frames_per_sample"]
    assert per["labels_over_plain"] == pytest.approx(per["frames_per_s"]["labels"] / per["frames_per_s"]["plain"])
    assert "goal_met" in r


@pytest.mark.slow
def test_summary_json(quick_results):
    summary = json.loads((quick_results / "summary.json").read_text())
    assert summary["failed"] == []
    assert set(summary["goals"]) == set(OURS) - {"decision_latency"}


def test_sample_futures_matches_one_call_per_latent():
    """PFPModel.sample_futures (what benchmark 2 times) gives the outputs of K separate calls."""
    cfg = PFPConfig.preset("debug")
    model = build_model(cfg).eval()
    context = random_batch(cfg, 2, frames=cfg.data.past_frames).select(keys.PIXELS, keys.COMMAND)
    latent = torch.randn(3, 2, cfg.distribution.latent_dim)
    with torch.no_grad():
        futures = model.sample_futures(context, 3, latent=latent)
        assert futures.batch_size == (3, 2)
        for i in range(3):
            one = model(context.clone().set(keys.LATENT, latent[i]))
            for key in (keys.PRED_SEGMENTATION, keys.PRED_DEPTH, keys.PRED_FLOW, keys.CONTROL_SPEED):
                torch.testing.assert_close(futures.get(key)[i], one.get(key))
        drawn = model.sample_futures(context, 4)
    assert drawn.get(keys.LATENT).shape == (4, 2, cfg.distribution.latent_dim)
    assert drawn.get(keys.LATENT).std(0).min() > 0  # independent draws, not one latent copied
    with pytest.raises(ValueError, match=r"must have shape \[K, \*batch, L\]"):
        model.sample_futures(context, 3, latent=latent[:, :1])


def test_encode_context_is_the_latent_free_part_of_a_call():
    cfg = PFPConfig.preset("debug")
    model = build_model(cfg).eval()
    context = random_batch(cfg, 2, frames=cfg.data.past_frames).select(keys.PIXELS, keys.COMMAND)
    with torch.no_grad():
        encoded = model.encode_context(context.clone())
        full = model(context.clone())
    for key in (keys.FEATURES, keys.DYNAMICS, keys.PRESENT_LOC, keys.PRESENT_SCALE):
        torch.testing.assert_close(encoded.get(key), full.get(key))
    assert keys.LATENT not in encoded.keys() and keys.PREDICTION not in encoded.keys()


def test_flow_bounds_on_a_tiny_intersection(tiny_intersection, tmp_path):
    import importlib.util

    spec = importlib.util.spec_from_file_location("flow_bounds", ROOT / "benchmarks" / "flow_bounds.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    main = module.main

    out = tmp_path / "bounds.md"
    assert main(["--data", str(tiny_intersection), "--fit-data", str(tiny_intersection), "--preset", "debug",
                 "--sequences", "4", "--out", str(out)]) == 0
    text = out.read_text()
    odometry = next(line for line in text.splitlines() if line.startswith("| odometry"))
    repeat = next(line for line in text.splitlines() if line.startswith("| Repeat frame"))
    cells = [float(c) for c in odometry.strip("|").split("|")[1:]]
    assert len(cells) == PFPConfig.preset("debug").data.future_frames + 1 and all(c >= 0 for c in cells)
    assert cells[0] < 2 * float(repeat.strip("|").split("|")[1])  # the present motion is known at the present


def test_present_depth_on_a_tiny_intersection(tiny_intersection, tmp_path, capsys):
    import importlib.util

    from pfp_rl.training.checkpoint import save_checkpoint

    spec = importlib.util.spec_from_file_location("present_depth", ROOT / "benchmarks" / "present_depth.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    cfg = PFPConfig.preset("debug").replace(data={"image_size": (32, 32)}, decoder={"present_path": "warp"})
    checkpoint = save_checkpoint(tmp_path / "warp.pt", model=build_model(cfg))
    assert module.main(["--checkpoint", str(checkpoint), "--data", str(tiny_intersection), "--sequences", "4"]) == 0
    rows = {line.split("|")[1].strip(): float(line.split("|")[2]) for line in capsys.readouterr().out.splitlines()
            if line.startswith("| ") and not line.startswith("| present-frame")}
    assert set(rows) == set(module.ROWS)
    assert rows["ray cast of the true segmentation"] < 1e-3 < rows["depth head"]  # the cast is the label's
    with pytest.raises(ValueError, match="has no present path"):
        module.present_depth_errors(str(save_checkpoint(tmp_path / "plain.pt", model=build_model("debug"))),
                                    [str(tiny_intersection)], sequences=4)


def test_ego_motion_bounds_on_a_tiny_intersection(tiny_intersection, tmp_path, capsys):
    import importlib.util
    import itertools

    from pfp_rl.data.sources import fixed_batches
    from pfp_rl.training.calibrate import calibrate_odometry
    from pfp_rl.training.checkpoint import save_checkpoint

    spec = importlib.util.spec_from_file_location("ego_motion_bounds", ROOT / "benchmarks" / "ego_motion_bounds.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    cfg = PFPConfig.preset("debug").replace(data={"image_size": (32, 32)}, decoder={
        "present_path": "warp", "pinned_class": 4, "odometry": True, "odometry_controls": "last", "learned_flow": False})
    torch.manual_seed(0)
    model = build_model(cfg)
    batches = itertools.cycle(fixed_batches([str(tiny_intersection)], cfg, sequences=16, batch_size=8))
    calibrate_odometry(model.parts["odometry"], lambda: next(batches), controls_index=cfg.data.present_index - 1,
                       batches=2)
    checkpoint = save_checkpoint(tmp_path / "odometry.pt", model=model)
    assert module.main(["--checkpoint", str(checkpoint), "--data", str(tiny_intersection), "--sequences", "8"]) == 0
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
            for line in capsys.readouterr().out.splitlines() if line.startswith("| ") and "moves along" not in line}
    assert set(rows) == set(module.SOURCES)
    flow = {source: float(cells[-1]) for source, cells in rows.items()}
    assert flow["true"] < flow["model"]  # the true future controls move the view as it moved
    with pytest.raises(ValueError, match="moves no view along an odometry"):
        module.ego_motion_bounds(str(save_checkpoint(tmp_path / "plain.pt", model=build_model("debug"))),
                                 [str(tiny_intersection)], sequences=4)
