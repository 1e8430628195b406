"""Training loop: outputs, exact resume, NaN guard, pre-training, data checks, and 2-rank DDP on CPU."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from pfp_rl.config import PFPConfig
from pfp_rl.data.sources import camera_scale, check_dataset, with_camera_scale
from pfp_rl.data.synthetic import random_batch, random_sampler
from pfp_rl.models import build_model
from pfp_rl.training.checkpoint import PERCEPTION_CHECKPOINT, CheckpointError, load_checkpoint, load_model
from pfp_rl.training.distributed import weights_digest
from pfp_rl.training.loop import TrainingDiverged, sample_diversity, train

REPO = Path(__file__).resolve().parents[2]


def _config(**train) -> PFPConfig:
    return PFPConfig.preset("debug").replace(train={"steps": 4, "checkpoint_every": 2, "eval_every": 4, **train})


def _train(config, out, **kw):
    return train(config, sample=random_sampler(config), out=out, progress=False, device="cpu", tensorboard=False, **kw)


def test_train_writes_checkpoint_logs_and_summary(tmp_path):
    cfg = _config()
    result = _train(cfg, tmp_path / "run")
    assert result.step == 4 and result.stopped == "steps"
    payload = load_checkpoint(tmp_path / "run" / "checkpoints" / "latest.pt")
    assert payload["step"] == 4 and payload["optimizer"] is not None and payload["rng"] is not None
    scalars = tmp_path / "run" / "logs" / "scalars"
    for name in ("train/loss", "train/loss_kl", "train/present_sigma", "eval/sample_diversity", "eval/present_sigma"):
        assert (scalars / f"{name}.csv").exists(), name
    rows = (scalars / "train" / "loss.csv").read_text().split()
    assert [int(r.split(",")[0]) for r in rows] == [1, 2, 3, 4]
    summary = json.loads((tmp_path / "run" / "train_summary.json").read_text())
    assert summary["step"] == 4 and set(summary["losses"]) >= {"loss_segmentation", "loss_kl", "present_sigma"}
    assert all(torch.isfinite(p).all() for p in load_model(result.checkpoint).parameters())


def test_resume_gives_the_same_weights_as_an_uninterrupted_run(tmp_path):
    cfg = _config(pretrain_steps=1)
    full = _train(cfg, tmp_path / "full")
    _train(cfg.replace(train={"steps": 2}), tmp_path / "split")
    resumed = _train(cfg, tmp_path / "split", resume=True)
    assert resumed.step == 4
    assert resumed.rank_digests == full.rank_digests
    a, b = (load_model(tmp_path / d / "checkpoints" / "latest.pt") for d in ("full", "split"))
    assert weights_digest(a) == weights_digest(b)
    assert not any(p.requires_grad for p in a.parts["perception"].semantic.parameters())  # frozen after pre-training


def test_resume_logs_each_step_once(tmp_path):
    # issue 14: --resume wrote duplicate CSV rows for the steps logged after the last checkpoint
    cfg = _config(log_every=1)
    _train(cfg.replace(train={"steps": 2}), tmp_path / "run")
    loss = tmp_path / "run" / "logs" / "scalars" / "train" / "loss.csv"
    with loss.open("a") as f:
        f.write("3,999.0\n")  # logged by a run killed after its checkpoint at step 2
    _train(cfg, tmp_path / "run", resume=True)
    steps = [float(line.split(",")[0]) for line in loss.read_text().splitlines()]
    assert steps == [1, 2, 3, 4] and "999" not in loss.read_text()


def test_a_second_run_starts_from_the_first_runs_pretrained_perception(tmp_path):
    cfg = _config(pretrain_steps=2, steps=2).replace(decoder={"present_path": "warp", "pinned_class": 4})
    _train(cfg, tmp_path / "first")
    perception = tmp_path / "first" / "checkpoints" / PERCEPTION_CHECKPOINT
    assert perception.exists()
    second = _train(cfg.replace(train={"seed": 1}), tmp_path / "second", perception_from=perception)
    a, b = load_model(perception), load_model(second.checkpoint)
    pairs = [(a.parts["present_heads"], b.parts["present_heads"]),
             (a.parts["perception"].semantic, b.parts["perception"].semantic)]
    for x, y in ((x, y) for one, two in pairs for x, y in zip(one.parameters(), two.parameters())):
        assert torch.equal(x, y) and not y.requires_grad
    assert not (tmp_path / "second" / "logs" / "scalars" / "pretrain").exists()  # no pre-training of its own


def test_pretraining_steps_at_its_own_learning_rate(tmp_path):
    cfg = _config(pretrain_steps=2, steps=1, lr=1e-2).replace(decoder={"present_path": "warp", "pinned_class": 4})
    torch.manual_seed(cfg.train.seed)
    start = build_model(cfg).parts["perception"].semantic.state_dict()

    def moved(config, name):  # largest change of a perception weight over the pre-training
        _train(config, tmp_path / name)
        trained = load_model(tmp_path / name / "checkpoints" / PERCEPTION_CHECKPOINT).parts["perception"].semantic
        return max((v.float() - start[k].float()).abs().max().item() for k, v in trained.state_dict().items()
                   if v.is_floating_point() and "running" not in k)

    # Adam moves each weight by about lr per step: 2 steps at 1e-2 against 2 at 1e-6
    assert moved(cfg, "at_lr") > 1e-3 > 1e-5 > moved(cfg.replace(train={"pretrain_lr": 1e-6}), "at_pretrain_lr")


def test_a_fine_tuning_run_starts_from_every_weight_of_the_checkpoint(tmp_path):
    cfg = _config(pretrain_steps=1, steps=2).replace(decoder={"present_path": "warp", "pinned_class": 4})
    first = _train(cfg, tmp_path / "first")
    # lr 1e-20: Adam moves each weight by about that, so every parameter must still be the first run's
    tuned = _train(cfg.replace(train={"seed": 1, "lr": 1e-20, "pretrain_steps": 5}), tmp_path / "tuned",
                   init_from=first.checkpoint)
    a, b = load_model(first.checkpoint), load_model(tuned.checkpoint)
    for (name, x), y in zip(a.named_parameters(), b.parameters()):
        assert torch.allclose(x, y, rtol=0, atol=1e-15), name
    assert not any(p.requires_grad for p in b.parts["perception"].semantic.parameters())
    assert not (tmp_path / "tuned" / "logs" / "scalars" / "pretrain").exists()  # no pre-training of its own
    with pytest.raises(CheckpointError, match="another model config"):
        _train(cfg.replace(decoder={"pinned_class": -1}), tmp_path / "other", init_from=first.checkpoint)
    # how the weights are used may change (FINE_TUNING_MAY_CHANGE), which weights there are may not
    unwarped = _train(cfg.replace(decoder={"warp_depth": False}), tmp_path / "unwarped", init_from=first.checkpoint)
    assert not load_model(unwarped.checkpoint).config.decoder.warp_depth
    with pytest.raises(ValueError, match="init_from or perception_from, not both"):
        _train(cfg, tmp_path / "both", init_from=first.checkpoint, perception_from=first.checkpoint)


def test_perception_from_a_run_without_pretraining_is_a_clear_error(tmp_path):
    first = _train(_config(steps=1), tmp_path / "first")
    with pytest.raises(CheckpointError, match="holds no pre-trained perception"):
        _train(_config(steps=1), tmp_path / "second", perception_from=first.checkpoint)


def test_an_existing_run_needs_resume_and_a_matching_config(tmp_path):
    cfg = _config(steps=2)
    _train(cfg, tmp_path / "run")
    with pytest.raises(CheckpointError, match="pass --resume"):
        _train(cfg, tmp_path / "run")
    with pytest.raises(CheckpointError, match="another model config"):
        _train(cfg.replace(dynamics={"model": "static"}), tmp_path / "run", resume=True)
    with pytest.raises(CheckpointError, match="No checkpoint"):
        _train(cfg, tmp_path / "fresh", resume=True)


def test_resume_from_a_truncated_checkpoint_is_a_clear_error(tmp_path):
    cfg = _config(steps=2)
    result = _train(cfg, tmp_path / "run")
    path = Path(result.checkpoint)
    path.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        _train(cfg.replace(train={"steps": 4}), tmp_path / "run", resume=True)


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    import pfp_rl.training.loop as train_module

    original = train_module.PFPLoss.from_config
    calls = {"n": 0}

    def poisoned(model, config):
        loss = original(model, config)
        forward = loss.forward

        def nan_after_two(td):
            out = forward(td)
            calls["n"] += 1
            if calls["n"] == 3:  # the third training step
                out["loss_depth"] = out["loss_depth"] * float("nan")
            return out

        loss.forward = nan_after_two
        return loss

    monkeypatch.setattr(train_module.PFPLoss, "from_config", staticmethod(poisoned))
    cfg = _config(eval_every=100)
    with pytest.raises(TrainingDiverged, match="non-finite at step 3.*loss_depth=nan.*last good checkpoint"):
        _train(cfg, tmp_path / "run")
    payload = load_checkpoint(tmp_path / "run" / "checkpoints" / "latest.pt")
    assert payload["step"] == 2
    assert all(torch.isfinite(v).all() for v in payload["model"].values() if v.is_floating_point())


def test_a_run_that_diverges_after_a_damaged_checkpoint_says_it_is_not_good(tmp_path, monkeypatch):
    # issue 14: the message called the last checkpoint good without looking at it
    import pfp_rl.training.loop as train_module

    original = train_module.PFPLoss.from_config
    latest = tmp_path / "run" / "checkpoints" / "latest.pt"

    def poisoned(model, config):
        loss = original(model, config)
        forward, calls = loss.forward, []

        def damaged_then_nan(td):
            out = forward(td)
            calls.append(1)
            if len(calls) == 3:  # the checkpoint of step 2 is damaged on disk, then the loss diverges
                latest.write_bytes(latest.read_bytes()[:1000])
                out["loss_depth"] = out["loss_depth"] * float("nan")
            return out

        loss.forward = damaged_then_nan
        return loss

    monkeypatch.setattr(train_module.PFPLoss, "from_config", staticmethod(poisoned))
    with pytest.raises(TrainingDiverged, match="non-finite at step 3.*the last checkpoint, .*latest.pt, is not good "
                                               "either .*truncated or corrupt"):
        _train(_config(eval_every=100), tmp_path / "run")


def test_time_budget_stops_with_a_checkpoint(tmp_path):
    result = _train(_config(steps=1000), tmp_path / "run", time_budget_s=0.0)
    assert result.stopped == "time_budget" and result.step == 0
    assert load_checkpoint(result.checkpoint)["step"] == 0


def test_sample_diversity_and_sigma_are_reported():
    cfg = PFPConfig.preset("debug")
    model = build_model(cfg).eval()
    with torch.no_grad():
        d = sample_diversity(model, random_batch(cfg, 2), samples=3)
    assert 0.0 <= d["sample_diversity"] <= 1.0 and d["present_sigma"] > 0 and "present_entropy" in d
    deterministic = build_model(cfg.replace(distribution={"probabilistic": False})).eval()
    with torch.no_grad():
        assert sample_diversity(deterministic, random_batch(cfg, 2), samples=3)["sample_diversity"] == 0.0


_MANIFEST = {"image_size": [32, 32], "classes": ["a"] * 6, "commands": ["s", "l", "r", "u"], "frames": 40,
             "episode_lengths": [20, 20], "frame_rate": 5}


@pytest.mark.parametrize("change, match", [
    ({"image_size": [64, 64]}, "collected at 64x64 pixels but the config .* expects 32x32"),
    ({"classes": ["a"] * 5}, "5 segmentation classes .*num_classes=6"),
    ({"commands": ["c"] * 6}, "6 commands .*num_commands=4"),
    ({"episode_lengths": [5, 6]}, "longest episode .* 6 frames, .* S = past_frames \\+ future_frames = 3 \\+ 4 = 7"),
    ({"frames": 0}, "holds no frames"),
    # issue 14: a 10 Hz dataset was evaluated with a 5 Hz model, its horizons labelled as 0.2 s steps
    ({"frame_rate": 10}, r"collected at 10 Hz .* data.frame_rate = 5 Hz.*--frame-rate 5"),
])
def test_incompatible_data_is_a_clear_error(change, match):
    with pytest.raises(ValueError, match=match):
        check_dataset({**_MANIFEST, **change}, PFPConfig.preset("debug"), path="data/x")
    check_dataset(_MANIFEST, PFPConfig.preset("debug"))


def test_data_of_another_camera_scale_is_a_clear_error():
    # the odometry map and every flow are in pixels of the camera the model learnt from
    cfg = PFPConfig.preset("debug").replace(data={"metres_per_pixel": 0.75})
    with pytest.raises(ValueError, match=r"collected at 1.0 m/px .*of data.metres_per_pixel = 0.75 m/px.*"
                                         r"--metres-per-pixel 0.75"):
        check_dataset({**_MANIFEST, "metres_per_pixel": 1.0}, cfg, path="data/x")
    check_dataset({**_MANIFEST, "metres_per_pixel": 0.75}, cfg)
    check_dataset({**_MANIFEST, "metres_per_pixel": 1.0}, cfg, check_scale=False)  # what a report measures
    check_dataset({**_MANIFEST, "metres_per_pixel": 1.0}, PFPConfig.preset("debug"))  # not recorded: not checked


def _manifest_only(root: Path, name: str, scale: float) -> Path:
    (root / name).mkdir()
    (root / name / "manifest.json").write_text(json.dumps(
        {**_MANIFEST, "scenario": name, "episodes": 2, "seeds": [0, 1], "capacity": 40, "metres_per_pixel": scale}))
    return root / name


def test_training_records_one_camera_scale_and_refuses_a_mix_for_the_odometry_map(tmp_path):
    junction, roundabout = _manifest_only(tmp_path, "j", 0.75), _manifest_only(tmp_path, "r", 0.75)
    highway = _manifest_only(tmp_path, "h", 1.0)
    cfg = PFPConfig.preset("debug")
    assert (camera_scale([junction, roundabout]), camera_scale([junction, highway])) == (0.75, None)
    assert with_camera_scale(cfg, [junction, roundabout]).data.metres_per_pixel == 0.75
    assert with_camera_scale(cfg, [junction, highway]).data.metres_per_pixel is None  # no odometry map: allowed
    odometry = cfg.replace(decoder={"present_path": "warp", "pinned_class": 4, "odometry": True})
    with pytest.raises(ValueError, match=r"mix camera scales .*0.75.*1.0.*--metres-per-pixel M.*odometry=false"):
        with_camera_scale(odometry, [junction, highway])
    chosen = cfg.replace(data={"metres_per_pixel": 0.5})
    assert with_camera_scale(chosen, [junction, highway]) is chosen  # set by the user: kept (and checked on load)


def test_missing_data_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="No expert dataset"):
        train(_config(), data=[tmp_path / "missing"], out=tmp_path / "run", progress=False, device="cpu")


_WORKER = """
import sys, torch
from pfp_rl.config import PFPConfig
from pfp_rl.data.synthetic import random_batch, random_sampler
from pfp_rl.training.loop import train
cfg = PFPConfig.preset("debug").replace(train={"steps": 3, "checkpoint_every": 2, "eval_every": 3})
def sample():
    return random_batch(cfg, cfg.train.batch_size, seed=int(torch.randint(0, 2**31, ())))
train(cfg, sample=sample, out=sys.argv[1], progress=False, device="cpu", tensorboard=False)
"""


@pytest.mark.slow
def test_two_ranks_under_torchrun_end_with_identical_weights(tmp_path):
    script = tmp_path / "worker.py"
    script.write_text(textwrap.dedent(_WORKER))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    proc = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", str(script),
         str(tmp_path / "run")], env=env, capture_output=True, text=True, timeout=180,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    summary = json.loads((tmp_path / "run" / "train_summary.json").read_text())
    assert summary["step"] == 3
    assert len(summary["rank_digests"]) == 2 and len(set(summary["rank_digests"])) == 1
    assert load_checkpoint(tmp_path / "run" / "checkpoints" / "latest.pt")["extra"]["world_size"] == 2


def test_perception_from_a_run_without_the_flow_estimator_names_the_missing_part(tmp_path):
    cfg = _config(pretrain_steps=1, steps=1).replace(decoder={"present_path": "warp"})
    first = _train(cfg, tmp_path / "first")
    with pytest.raises(CheckpointError, match="has no pre-trained flow estimator.*decoder.present_flow=True"):
        _train(cfg.replace(decoder={"present_flow": True}), tmp_path / "second",
               perception_from=Path(first.checkpoint).with_name(PERCEPTION_CHECKPOINT))



def test_a_fresh_odometry_run_calibrates_once_and_a_resumed_one_keeps_its_fit(tmp_path, tiny_intersection):
    cfg = _config(steps=2).replace(decoder={"present_path": "warp", "pinned_class": 4, "odometry": True})
    common = dict(data=[tiny_intersection], out=tmp_path / "run", progress=False, device="cpu", tensorboard=False)
    train(cfg, **common)
    trained = load_model(tmp_path / "run" / "checkpoints" / "latest.pt")
    fitted = trained.parts["odometry"].motion.weight
    manifest = json.loads((tiny_intersection / "manifest.json").read_text())
    assert trained.config.data.metres_per_pixel == manifest["metres_per_pixel"]  # the data's camera, recorded
    # forward motion scrolls the view by (1 / frame rate) / (metres per pixel) pixels per m/s
    assert fitted[2, 0].item() == pytest.approx(1 / manifest["frame_rate"] / manifest["metres_per_pixel"], rel=0.1)
    log = tmp_path / "run" / "logs" / "scalars" / "calibrate" / "odometry_epe.csv"
    assert len(log.read_text().splitlines()) == 1
    train(cfg.replace(train={"steps": 3}), resume=True, **common)  # resumes with the scale its checkpoint recorded
    assert len(log.read_text().splitlines()) == 1  # not fitted again: the checkpoint's map goes on training
