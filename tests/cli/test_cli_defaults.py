"""eval / visualize / drive on a fresh install: the shipped checkpoint and freshly collected data."""
from __future__ import annotations

import json

import pytest

import pfp_rl.study.run
import pfp_rl.study.settings
from pfp_rl.cli import main
from pfp_rl.cli.defaults import checkpoint_or_default, data_or_fresh
from pfp_rl.config import PFPConfig
from pfp_rl.data.dataset import MANIFEST
from pfp_rl.models import build_model
from pfp_rl.training.checkpoint import save_checkpoint


@pytest.fixture
def shipped(tmp_path, monkeypatch):
    """A debug model installed as the shipped default checkpoint."""
    assets = tmp_path / "assets"
    assets.mkdir()
    save_checkpoint(assets / pfp_rl.study.run.DEFAULT_CHECKPOINTS["model"], model=build_model("debug"), rng=False)
    monkeypatch.setattr(pfp_rl.study.settings, "ASSETS", assets)
    return assets / pfp_rl.study.run.DEFAULT_CHECKPOINTS["model"]


def test_an_explicit_checkpoint_wins(shipped):
    assert checkpoint_or_default("mine.pt") == "mine.pt"
    assert checkpoint_or_default(None) == str(shipped)


def test_no_shipped_checkpoint_says_what_to_pass(tmp_path, monkeypatch):
    monkeypatch.setattr(pfp_rl.study.settings, "ASSETS", tmp_path)
    with pytest.raises(FileNotFoundError, match="Pass --checkpoint CKPT"):
        checkpoint_or_default(None, "planner")


def test_fresh_data_matches_the_checkpoint_and_is_reused(shipped, tmp_path):
    paths = data_or_fresh(None, str(shipped), tmp_path, episodes=1)
    manifest = json.loads((tmp_path / "data" / "intersection" / MANIFEST).read_text())
    assert paths == [str(tmp_path / "data" / "intersection")] and manifest["episodes"] == 1
    assert tuple(manifest["image_size"]) == PFPConfig.preset("debug").data.image_size
    assert data_or_fresh(None, str(shipped), tmp_path, episodes=1) == paths  # no second collection
    assert data_or_fresh(["given"], str(shipped), tmp_path) == ["given"]


@pytest.mark.slow
def test_visualize_runs_with_no_arguments(shipped, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["visualize", "--sequences", "1", "--samples", "2", "--no-gif"]) == 0
    assert (tmp_path / "pfp_pictures" / "sequence_0.png").stat().st_size > 0
    assert "using the shipped model checkpoint" in capsys.readouterr().out


def test_every_sub_command_maps_errors_to_exit_codes(capsys, monkeypatch):
    """One mapping for all sub-commands: bad input -> 2 with a message, a diverged run -> 3, bugs propagate."""
    from pfp_rl.cli.errors import BAD_INPUT, DIVERGED, run_reporting_errors
    from pfp_rl.training.checkpoint import CheckpointError
    from pfp_rl.training.loop import TrainingDiverged

    def raising(error):
        def run():
            raise error
        return run

    for error in (ValueError("bad size"), FileNotFoundError("no data"), CheckpointError("truncated")):
        assert run_reporting_errors("eval", raising(error)) == BAD_INPUT
        assert capsys.readouterr().err == f"pfp-rl eval: error: {error}\n"
    assert run_reporting_errors("train", raising(TrainingDiverged("loss is nan"))) == DIVERGED
    assert "pfp-rl train: training diverged: loss is nan" in capsys.readouterr().err
    assert run_reporting_errors("demo", lambda: None) == 0
    with pytest.raises(KeyError):
        run_reporting_errors("demo", raising(KeyError("a bug keeps its traceback")))
