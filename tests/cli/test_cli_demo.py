"""The train / eval / visualize / demo commands, end to end on the debug preset, and their errors."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from pfp_rl.cli import build_parser
from pfp_rl.cli.train import parse_overrides
from pfp_rl.config import SHIPPED_DECODER_SWITCHES, PFPConfig
from pfp_rl.study.demo import DEMO_SIZES
from pfp_rl.training.checkpoint import load_model

REPO = Path(__file__).resolve().parents[2]


def test_commands_are_registered():
    parser = build_parser()
    for command in ("train", "eval", "visualize", "demo"):
        args = {"train": ["--data", "d", "--out", "o"], "eval": ["--checkpoint", "c", "--data", "d"],
                "visualize": ["--checkpoint", "c", "--data", "d"], "demo": []}[command]
        assert callable(parser.parse_args([command, *args]).func)


def test_config_overrides():
    cfg = parse_overrides(PFPConfig.preset("debug"), ["dynamics.model=static", "distribution.probabilistic=false",
                                                       "dynamics.channels=[8, 8]"])
    assert cfg.dynamics.model == "static" and not cfg.distribution.probabilistic and cfg.dynamics.channels == (8, 8)
    with pytest.raises(ValueError, match="Unknown field 'modle'"):
        parse_overrides(cfg, ["dynamics.modle=static"])
    with pytest.raises(ValueError, match="PART.FIELD=VALUE"):
        parse_overrides(cfg, ["static"])


@pytest.mark.parametrize("text, expected", [("False", False), ("false", False), ("0", False), ("no", False),
                                            ("True", True), ("1", True), ("on", True)])
def test_set_parses_a_bool_field_as_a_bool(text, expected):
    # issue 14: "--set distribution.probabilistic=False" used to keep the string "False", which is truthy
    cfg = parse_overrides(PFPConfig.preset("debug"), [f"distribution.probabilistic={text}"])
    assert cfg.distribution.probabilistic is expected


@pytest.mark.parametrize("item, match", [
    ("distribution.probabilistic=maybe", r"distribution.probabilistic='maybe': expected a bool"),
    ("train.lr=fast", r"train.lr='fast': expected a number"),
    ("future.layers=2.5", r"future.layers='2.5': expected an int"),
    ("dynamics.channels=[8, x]", r"dynamics.channels='\[8, x\]': expected integers"),
    ("data.metres_per_pixel=wide", r"data.metres_per_pixel='wide': expected a number"),
])
def test_set_refuses_a_value_of_the_wrong_type_naming_field_value_and_type(item, match):
    with pytest.raises(ValueError, match=match):
        parse_overrides(PFPConfig.preset("debug"), [item])


def test_set_parses_numbers_and_tuples_to_the_field_types():
    cfg = parse_overrides(PFPConfig.preset("debug"), ["train.lr=3e-4", "future.layers=2", "dynamics.channels=8,16",
                                                      "control.trunk=[32]"])
    assert cfg.train.lr == 3e-4 and cfg.future.layers == 2 and cfg.dynamics.channels == (8, 16)
    assert cfg.control.trunk == (32,)


def test_set_parses_an_optional_field_as_its_type_or_none():
    cfg = parse_overrides(PFPConfig.preset("debug"), ["data.metres_per_pixel=0.75", "train.pretrain_lr=1e-3"])
    assert (cfg.data.metres_per_pixel, cfg.train.pretrain_lr) == (0.75, 1e-3)
    assert parse_overrides(cfg, ["data.metres_per_pixel=None"]).data.metres_per_pixel is None


@pytest.fixture(scope="module")
def quick_demo(tmp_path_factory, run_cli):
    out = tmp_path_factory.mktemp("demo")
    proc = run_cli("demo", "--quick", "--out", str(out), "--no-progress")
    return out, proc


@pytest.mark.slow
def test_quick_demo_runs_end_to_end(quick_demo):
    out, proc = quick_demo
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    summary = json.loads((out / "demo_summary.json").read_text())
    for key in ("checkpoint", "world_model", "eval_markdown", "eval_json"):
        assert Path(summary[key]).exists(), key
    assert Path(summary["checkpoint"]) == out / "model.pt"  # the world model + its fit, with the shipped switches
    demo_model, fitted = load_model(summary["checkpoint"]), load_model(out / "forecast" / "checkpoints" / "latest.pt")
    assert demo_model.config.decoder.odometry_controls == "predicted"
    assert demo_model.config.decoder.vehicle_motion
    assert demo_model.config.decoder.forecast_stopped_speed == SHIPPED_DECODER_SWITCHES["forecast_stopped_speed"]
    assert all(torch.equal(a, b) for a, b in zip(demo_model.state_dict().values(), fitted.state_dict().values()))
    assert "fit_forecast" in summary["seconds"] and "against the last controls'" in proc.stdout
    assert Path(summary["pictures"][0]).exists() and Path(summary["pictures"][0]).with_suffix(".gif").exists()
    assert "Repeat frame" in Path(summary["eval_markdown"]).read_text()
    assert "pictures:" in proc.stdout and "tables:" in proc.stdout and "checkpoint:" in proc.stdout


@pytest.mark.slow
def test_eval_and_visualize_commands(quick_demo, tmp_path, run_cli):
    out, proc = quick_demo
    assert proc.returncode == 0
    ckpt, data = out / "run" / "checkpoints" / "latest.pt", out / "data" / "test_intersection"
    ev = run_cli("eval", "--checkpoint", str(ckpt), "--data", str(data), "--sequences", "2", "--samples", "2",
              "--out", str(tmp_path / "eval"), "--device", "cpu")
    assert ev.returncode == 0, ev.stderr[-3000:]
    assert "Table 1" in ev.stdout and (tmp_path / "eval" / "eval.json").exists()
    vis = run_cli("visualize", "--checkpoint", str(ckpt), "--data", str(data), "--sequences", "1", "--samples", "2",
               "--out", str(tmp_path / "pictures"), "--no-gif", "--device", "cpu")
    assert vis.returncode == 0, vis.stderr[-3000:]
    assert (tmp_path / "pictures" / "sequence_0.png").exists()


@pytest.mark.slow
def test_train_command_resumes_the_demo_run(quick_demo, run_cli):
    out, proc = quick_demo
    assert proc.returncode == 0
    decoder = [f"--set=decoder.{k}={v}" for k, v in DEMO_SIZES["quick"].decoder.items()]  # the demo's model
    tr = run_cli("train", "--data", str(out / "data" / "intersection"), "--preset", "debug", *decoder,
              "--out", str(out / "run"), "--steps", "6", "--batch-size", "2", "--pretrain-steps", "2", "--resume",
              "--no-progress", "--device", "cpu")
    assert tr.returncode == 0, tr.stderr[-3000:]
    assert "trained 6 steps" in tr.stdout


@pytest.mark.slow
def test_bad_input_gives_clear_errors(quick_demo, tmp_path, run_cli):
    out, _ = quick_demo
    data = out / "data" / "intersection"
    wrong = run_cli("train", "--data", str(data), "--preset", "cpu", "--out", str(tmp_path / "run"), "--no-progress")
    assert wrong.returncode == 2 and "collected at 32x32 pixels but the config ('cpu') expects 64x64" in wrong.stderr
    missing = run_cli("train", "--data", str(tmp_path / "nothing"), "--preset", "debug", "--out", str(tmp_path / "r"))
    assert missing.returncode == 2 and "No expert dataset" in missing.stderr
    broken = tmp_path / "broken.pt"
    broken.write_bytes((out / "run" / "checkpoints" / "latest.pt").read_bytes()[:2000])
    ev = run_cli("eval", "--checkpoint", str(broken), "--data", str(data))
    assert ev.returncode == 2 and "truncated or corrupt" in ev.stderr


@pytest.mark.slow
def test_model_report_writes_per_scenario_tables(quick_demo, tmp_path):
    out, proc = quick_demo
    assert proc.returncode == 0
    report = tmp_path / "not_yet" / "MODEL.md"  # its folder is made before the evaluation, not after
    run = subprocess.run([sys.executable, str(REPO / "benchmarks" / "model_report.py"), "--checkpoint",
                          str(out / "run" / "checkpoints" / "latest.pt"), "--data", str(out / "data" / "test_intersection"),
                          "--sequences", "2", "--out", str(report)],
                         env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True, text=True, timeout=170)
    assert run.returncode == 0, run.stderr[-3000:]
    text = report.read_text()
    assert "### intersection" in text and "Repeat frame" in text and "Constant motion" in text
    assert "Per-class IoU" in text and "Samples differ on" in text
    assert json.loads(report.with_suffix(".json").read_text())["intersection"]["report"]["sequences"] == 2
