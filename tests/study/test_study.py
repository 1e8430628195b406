"""The study pipeline: variants, settings, the report renderer, and a ``--quick`` smoke run."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from pfp_rl.config import TEMPORAL_BLOCK_ABLATIONS, TEMPORAL_MODELS, PFPConfig
from pfp_rl.study.report import render_report
from pfp_rl.study.run import StudySettings
from pfp_rl.study.tables import build_tables
from pfp_rl.study.variants import PAPER_ABLATIONS, PAPER_TABLE1, PAPER_TABLE2, PAPER_TABLE4, study_variants

TABLE_HEADINGS = ("## Table 1", "## Table 2", "## Table 4", "## Appendix A.3", "## Closed-loop driving",
                  "entropy flag", "## Latent collapse", "## The paper's claims")


def test_variants_cover_every_table_and_build():
    variants = {v.name: v for v in study_variants()}
    assert len(variants) == len(study_variants()), "variant names must be unique"
    paper_rows = set(PAPER_TABLE1) | set(PAPER_TABLE2) | set(PAPER_TABLE4) | set(PAPER_ABLATIONS)
    assert paper_rows - {"repeat_frame"} <= set(variants)
    base = PFPConfig.preset("debug")
    for variant in variants.values():
        config = variant.config(base)  # every override is a valid config
        assert config.dynamics.model in TEMPORAL_MODELS
    only_control = variants["control_only"].config(base).loss
    assert only_control.lambda_future_prediction == 0 and only_control.lambda_probabilistic == 0
    ablations = {v.config(base).dynamics.ablation for v in variants.values() if v.name.startswith("ablation")}
    assert ablations | {"v"} == set(TEMPORAL_BLOCK_ABLATIONS)
    assert variants["planner"].config(base).future.action_conditioning


def test_settings_errors_name_the_value():
    with pytest.raises(ValueError, match="Unknown study variants \\['nope'\\]"):
        StudySettings(variants=("nope",))
    with pytest.raises(ValueError, match="num_samples must be >= 2"):
        StudySettings(num_samples=1)
    with pytest.raises(ValueError, match="ship_default ships cpu-preset"):
        StudySettings(preset="debug", ship_default=True)


def test_an_empty_study_renders_every_table_as_partial():
    results = {"study": {}, "variants": {}, "drive": {}}
    text = render_report(results, partial=True)
    assert "PARTIAL" in text
    for heading in TABLE_HEADINGS:
        assert heading in text
    tables = build_tables(results)
    assert all(claim["holds"] is None for claim in tables["claims"])


def _results(report: dict) -> dict:
    record = {"eval": report, "config": {"distribution": {"probabilistic": True}}, "train": {},
              "seconds": {"train": 1.0, "eval": 1.0}}
    return {"study": {}, "variants": {"temporal_block-prob": record}, "drive": {}}


def test_constant_motion_stands_beside_repeat_frame_and_older_studies_render_dashes():
    from pfp_rl.data.synthetic import random_batch
    from pfp_rl.evaluation.evaluate import evaluate
    from pfp_rl.models import build_model

    cfg = PFPConfig.preset("debug")
    report = evaluate(build_model(cfg), [random_batch(cfg, 2)], num_samples=2)
    tables = build_tables(_results(report))
    table1 = {r["variant"]: r for r in tables["table1"]}
    assert [r["variant"] for r in tables["table1"][:3]] == ["repeat_frame", "constant_motion", "warp_true_flow"]
    assert table1["constant_motion"]["segmentation"] == report["perception"]["constant_motion"]["mean"]["segmentation"]
    assert table1["temporal_block-prob"]["m_perception_vs_constant_motion"] == (
        report["perception"]["sample"]["mean"]["m_perception_vs_constant_motion"])
    assert [r["variant"] for r in tables["ablations"][:2]] == ["repeat_frame", "constant_motion"]
    text = render_report(_results(report), partial=True)
    assert "M_perc. vs const. motion" in text and "oracle, uses future labels" in text

    # A study evaluated before the baseline existed: its rows and column are dashes, not errors.
    for name in ("constant_motion", "warp_true_flow"):
        del report["perception"][name]
    for scores in report["perception"].values():
        del scores["m_perception_vs_constant_motion"], scores["mean"]["m_perception_vs_constant_motion"]
    text = render_report(_results(report), partial=True)
    row = next(line for line in text.splitlines() if line.startswith("| | Constant motion"))
    assert set(row.strip("| ").split(" | ")[1:]) == {"–"}


@pytest.mark.slow
def test_quick_study_writes_every_table_and_resumes(tmp_path: Path):
    out = tmp_path / "study"
    cmd = [sys.executable, str(Path(__file__).resolve().parents[2] / "benchmarks" / "study.py"), "--quick",
           "--out", str(out)]
    # A budget spent by the data collection: nothing trained, a partial report with every table.
    cut = subprocess.run(cmd + ["--time-budget", "0.5"], capture_output=True, text=True, timeout=600)
    assert cut.returncode == 0, cut.stdout[-3000:] + cut.stderr[-3000:]
    assert "PARTIAL" in (out / "RESULTS.md").read_text()
    assert json.loads((out / "RESULTS.json").read_text())["status"] == "partial"

    # Two variants side by side in worker processes, then the rest in-process: both write done.json.
    pair = subprocess.run(cmd + ["--jobs", "2", "--variants", "temporal_block-prob", "static"], capture_output=True,
                          text=True, timeout=600)
    assert pair.returncode == 0, pair.stdout[-3000:] + pair.stderr[-3000:]
    assert pair.stdout.count(": done in") == 2

    first = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    assert first.stdout.count("done, skipped") == 2
    report = (out / "RESULTS.md").read_text()
    for heading in TABLE_HEADINGS:
        assert heading in report, heading
    assert "Smoke run" in report and "PARTIAL" not in report
    payload = json.loads((out / "RESULTS.json").read_text())
    assert payload["status"] == "complete"
    assert sorted(payload["finished_variants"]) == sorted(v.name for v in study_variants())
    tables = payload["tables"]
    assert all(row["finished"] for row in tables["table1"])
    assert {row["policy"] for row in tables["driving"]} == {"expert", "imitation", "plan"}
    assert tables["entropy"] and tables["latent_collapse"]
    for variant in study_variants():
        assert (out / "runs" / variant.name / "done.json").exists()
        assert (out / "runs" / variant.name / "checkpoints" / "latest.pt").exists()

    stamps = {p: p.stat().st_mtime_ns for p in out.glob("runs/*/done.json")}
    second = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert second.returncode == 0, second.stdout[-3000:] + second.stderr[-3000:]
    assert second.stdout.count("done, skipped") == len(study_variants())
    assert "training" not in second.stdout
    assert stamps == {p: p.stat().st_mtime_ns for p in out.glob("runs/*/done.json")}
    assert len(json.loads((out / "study.json").read_text())["invocations"]) == 4
