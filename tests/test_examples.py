"""Smoke runs of every example on the debug preset, as a user would run them (subprocesses)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _run(script: str, *args: str, cwd: Path) -> str:
    proc = subprocess.run([sys.executable, str(EXAMPLES / script), *args], cwd=cwd, capture_output=True, text=True,
                          timeout=120, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, f"{script} failed:\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout


@pytest.mark.slow
def test_01_collect_then_02_conditional_imitation(tmp_path):
    out = _run("01_collect_with_collector.py", "--frames", "24", "--out", "rb", cwd=tmp_path)
    assert "24 frames" in out and (tmp_path / "rb").is_dir()
    out = _run("02_conditional_imitation.py", "--data", "rb", "--steps", "2", "--batch-size", "2",
               "--logdir", "logs", cwd=tmp_path)
    assert "2 steps" in out
    assert (tmp_path / "logs" / "conditional_imitation" / "scalars" / "loss_control.csv").exists()


@pytest.mark.slow
def test_03_imagined_rollouts(tmp_path):
    out = _run("03_imagined_rollouts.py", "--samples", "2", "--steps", "2", "--out", "futures.png", cwd=tmp_path)
    assert "2 futures" in out and (tmp_path / "futures.png").stat().st_size > 0


@pytest.mark.slow
def test_04_planning(tmp_path):
    out = _run("04_planning.py", "--episodes", "1", "--steps", "2", "--candidates", "6", "--top-k", "2",
               "--optim-steps", "1", cwd=tmp_path)
    assert "'steps': 2" in out
