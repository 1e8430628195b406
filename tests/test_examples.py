"""Smoke runs of every example, as a user would run them (subprocesses), on small sizes.

Examples 01, 02 and 04 default to the shipped checkpoints (the cpu preset's 64x64 views).
"""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import imageio.v2 as imageio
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
    out = _run("02_conditional_imitation.py", "--data", "rb", "--steps", "15", "--batch-size", "2",
               "--logdir", "logs", cwd=tmp_path)
    assert (tmp_path / "logs" / "conditional_imitation" / "scalars" / "loss_control.csv").exists()
    # issue 15: the loss went 883 -> 893, so a user saw nothing learn; now a fresh head on the shipped model
    before, after = map(float, re.search(r"15 steps: loss_control on 8 fixed windows (\S+) -> (\S+) ", out).groups())
    assert after < before, out


@pytest.mark.slow
def test_03_imagined_rollouts(tmp_path):
    out = _run("03_imagined_rollouts.py", "--samples", "2", "--steps", "2", "--out", "futures.png", cwd=tmp_path)
    assert "2 futures" in out and (tmp_path / "futures.png").stat().st_size > 0


@pytest.mark.slow
def test_04_planning_writes_a_gif_of_the_drive(tmp_path):
    out = _run("04_planning.py", "--episodes", "1", "--steps", "2", "--candidates", "6", "--top-k", "2",
               "--optim-steps", "1", "--out", "drive.gif", cwd=tmp_path)
    assert "'steps': 2" in out and "-> drive.gif" in out
    assert len(imageio.mimread(tmp_path / "drive.gif")) == 2  # one frame of the ego camera per step
