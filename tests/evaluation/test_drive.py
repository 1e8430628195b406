"""Closed-loop driving: metrics, tables, videos, the imagination along an episode, and the CLI."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

from pfp_rl.config import PFPConfig
from pfp_rl.envs.scenarios import SCENARIOS
from pfp_rl.evaluation.drive import drive, format_table, imagine_along, summarize, write_results
from pfp_rl.models import build_model
from pfp_rl.training.checkpoint import save_checkpoint

CFG = PFPConfig.preset("debug").replace(future={"action_conditioning": True})


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "model.pt", model=build_model(CFG), rng=False)


def test_expert_drives_and_reports_metrics(tmp_path):
    results = drive("expert", scenario="highway", episodes=2, max_steps=3, image_size=(32, 32))
    assert [r.episode for r in results] == [0, 1] and all(r.steps == 3 for r in results)
    r = results[0]
    assert r.mean_speed > 0 and r.distance == pytest.approx(r.mean_speed * 3 / 5)
    assert 0 <= r.completion <= 1 and 0 <= r.on_road <= 1 and not r.collision
    summary = summarize(results)
    assert summary["episodes"] == 2 and summary["collision_rate"] == 0.0
    table = format_table(results)
    assert table.count("\n") == 4 and "| **mean** |" in table and "completion" in table
    path = write_results(results, tmp_path / "drive.md")
    assert json.loads(path.with_suffix(".json").read_text())["summary"]["episodes"] == 2


def test_imitation_with_a_checkpoint_writes_a_video(checkpoint, tmp_path):
    results = drive("imitation", checkpoint=checkpoint, scenario="highway", episodes=1, max_steps=3,
                    video_dir=tmp_path)
    assert results[0].steps == 3 and results[0].decision_ms > 0
    assert (tmp_path / "imitation_highway_ep0.gif").stat().st_size > 0


@pytest.mark.parametrize("scenario", list(SCENARIOS))
def test_drive_runs_on_every_scenario_it_offers(scenario, checkpoint):
    # merge-v0 has no "duration" in its config: the time limit falls back to MAX_EPISODE_SECONDS
    for policy in ("expert", "imitation"):
        results = drive(policy, checkpoint=None if policy == "expert" else checkpoint, scenario=scenario,
                        episodes=1, max_steps=3, image_size=CFG.data.image_size)
        assert results[0].scenario == scenario and results[0].steps == 3, (policy, results)


def test_drive_views_the_scene_at_the_scale_asked_for(monkeypatch):
    # the study drives every scenario at its one camera scale, not at each scenario's default
    import pfp_rl.evaluation.drive as driving

    views = []

    def recording(*args, **kwargs):
        env = make_highway_env(*args, **kwargs)
        views.append(env.session.spec.metres_per_pixel)
        return env

    make_highway_env = driving.make_highway_env
    monkeypatch.setattr(driving, "make_highway_env", recording)
    drive("expert", scenario="highway", episodes=1, max_steps=1, image_size=(32, 32), metres_per_pixel=0.75)
    drive("expert", scenario="highway", episodes=1, max_steps=1, image_size=(32, 32))
    assert views == [0.75, SCENARIOS["highway"].metres_per_pixel] == [0.75, 1.0]


def test_policies_that_need_a_model_say_so():
    with pytest.raises(ValueError, match="--checkpoint"):
        drive("imitation", episodes=1, max_steps=1)
    with pytest.raises(ValueError, match="Unknown policy"):
        drive("random", episodes=1, max_steps=1)


def test_imagine_along_an_episode():
    model = build_model(CFG).eval()
    h, w = CFG.data.image_size
    seg = imagine_along(model, torch.zeros(5, 3, h, w, dtype=torch.uint8), torch.zeros(5, 2), chunk=2)
    assert seg.shape == (5, CFG.data.future_frames, h, w) and seg.dtype == torch.int64


@pytest.mark.slow
def test_cli_drive_plan(checkpoint, tmp_path):
    out = tmp_path / "drive.md"
    cmd = [sys.executable, "-c", "import sys; from pfp_rl.cli import main; sys.exit(main())", "drive",
           "--policy", "plan", "--planner", "mppi", "--checkpoint", str(checkpoint), "--prior", "none", "--episodes", "1",
           "--max-steps", "2", "--candidates", "6", "--top-k", "2", "--optim-steps", "1", "--output", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr
    assert "| plan | highway |" in proc.stdout and out.exists() and out.with_suffix(".json").exists()


@pytest.mark.slow
def test_cli_drive_error_is_a_message(tmp_path):
    missing = tmp_path / "nowhere.pt"
    cmd = [sys.executable, "-c", "import sys; from pfp_rl.cli import main; sys.exit(main())", "drive",
           "--policy", "plan", "--checkpoint", str(missing), "--episodes", "1"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 2 and str(missing) in proc.stderr and "Traceback" not in proc.stderr


def test_leaving_the_road_is_counted_in_completion_and_does_not_end_the_episode():
    from pfp_rl import keys
    from pfp_rl.envs.highway import make_highway_env
    from pfp_rl.evaluation.drive import _episode
    from pfp_rl.policies import with_init_tracker

    env = with_init_tracker(make_highway_env("highway", image_size=(32, 32), seed=0, command="straight"))
    limit = env.base_env.session.frame_limit
    steer_right = lambda td: td.set(keys.ACTION, torch.tensor([0.0, 0.3]))  # noqa: E731 - off the lanes
    result, frames = _episode(env, steer_right, policy="steer", episode=0, steps_cap=15, limit=limit, record=True)
    env.close()
    on_road = frames[5]  # highway-env's vehicle.on_road after each step (after pixels, odometry, commands, actions, speeds)
    assert frames[2].shape == (15,) and frames[2].dtype == torch.int64  # the command of each frame
    assert result.steps == 15 and not result.collision  # highway-env does not end it, and neither does drive
    assert result.on_road == pytest.approx(sum(on_road) / 15) and not all(on_road) and on_road[0]
    # completion stops at the first step off the road: the steps before it, over the time limit
    assert result.completion == pytest.approx(on_road.index(False) / limit)


def test_an_odometry_model_imagines_along_an_episode_and_plans_from_the_env_speed(tmp_path):
    config = CFG.replace(decoder={"present_path": "warp", "pinned_class": 4, "odometry": True})
    torch.manual_seed(0)
    path = save_checkpoint(tmp_path / "odometry.pt", model=build_model(config), rng=False)
    h, w = config.data.image_size
    model = build_model(config).eval()
    with pytest.raises(ValueError, match=r"needs odometry \[S, 2\]"):
        imagine_along(model, torch.zeros(5, 3, h, w, dtype=torch.uint8), torch.zeros(5, 2))
    seg = imagine_along(model, torch.zeros(5, 3, h, w, dtype=torch.uint8), torch.zeros(5, 2), odometry=torch.ones(5, 2))
    assert seg.shape == (5, config.data.future_frames, h, w)
    results = drive("plan", checkpoint=path, scenario="highway", episodes=1, max_steps=2, video_dir=tmp_path,
                    num_candidates=6, top_k=2, optim_steps=1)
    assert results[0].steps == 2 and (tmp_path / "plan_highway_ep0.gif").stat().st_size > 0


def test_a_forecasting_model_imagines_along_an_episode_with_its_commands(tmp_path):
    config = CFG.replace(decoder={"present_path": "warp", "pinned_class": 4, "odometry": True,
                                  "odometry_controls": "predicted"})
    torch.manual_seed(0)
    model = build_model(config).eval()
    h, w = config.data.image_size
    pixels, odometry = torch.zeros(5, 3, h, w, dtype=torch.uint8), torch.ones(5, 2)
    with pytest.raises(ValueError, match=r"needs commands \[S\] = \(5,\)"):
        imagine_along(model, pixels, torch.zeros(5, 2), odometry=odometry)
    seg = imagine_along(model, pixels, torch.zeros(5, 2), odometry=odometry, commands=torch.zeros(5, dtype=torch.long))
    assert seg.shape == (5, config.data.future_frames, h, w)
    path = save_checkpoint(tmp_path / "forecast.pt", model=model, rng=False)
    results = drive("imitation", checkpoint=path, scenario="highway", episodes=1, max_steps=2, video_dir=tmp_path)
    assert results[0].steps == 2 and (tmp_path / "imitation_highway_ep0.gif").stat().st_size > 0


@pytest.mark.parametrize("controls, read", [("last", 0), ("next", 1)])
def test_imagine_along_reads_the_controls_the_model_was_trained_on(controls, read):
    # row s of an episode's odometry is what the env observed at frame s: applied over s-1 -> s. A "last"
    # model imagining from step s reads that row; a "next" model reads row s + 1, the control then taken.
    config = CFG.replace(decoder={"present_path": "warp", "pinned_class": 4, "odometry": True,
                                  "odometry_controls": controls})
    torch.manual_seed(0)
    model = build_model(config).eval()
    model.parts["odometry"].motion.weight.data.copy_(torch.tensor([[0.0, -0.04], [0.0, -0.7], [0.27, 0.0]]))
    head = model.parts["present_heads"].segmentation.head  # untrained: one class everywhere, unless sharpened
    head.bias.data.zero_()
    head.weight.data.mul_(50)
    h, w = config.data.image_size
    pixels = torch.randint(0, 255, (6, 3, h, w), dtype=torch.uint8)
    odometry = torch.tensor([[3.0, 0.0]]).repeat(6, 1)
    s = 3
    base = imagine_along(model, pixels, torch.zeros(6, 2), odometry=odometry)[s]
    for row in (s, s + 1):
        changed = odometry.clone()
        changed[row] = torch.tensor([9.0, 0.2])
        moved = not torch.equal(imagine_along(model, pixels, torch.zeros(6, 2), odometry=changed)[s], base)
        assert moved == (row == s + read), (controls, row)


def test_a_planner_on_a_forecaster_corrects_an_imitation_prior(tmp_path, checkpoint):
    # a model that is not action-conditioned: the candidate actions drive its odometry (kinematics from the env)
    config = PFPConfig.preset("debug").replace(decoder={"present_path": "warp", "pinned_class": 4, "odometry": True})
    torch.manual_seed(0)
    path = save_checkpoint(tmp_path / "forecaster.pt", model=build_model(config), rng=False)
    results = drive("plan", checkpoint=path, prior=checkpoint, scenario="intersection", episodes=1, max_steps=2,
                    num_candidates=6, top_k=2, optim_steps=1)
    assert results[0].steps == 2 and results[0].decision_ms > 0


@pytest.mark.slow
def test_cli_drive_prior_needs_the_planner(checkpoint):
    cmd = [sys.executable, "-c", "import sys; from pfp_rl.cli import main; sys.exit(main())", "drive",
           "--policy", "imitation", "--checkpoint", str(checkpoint), "--prior", str(checkpoint), "--episodes", "1"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 2 and "--prior is the imitation policy a planner corrects" in proc.stderr


@pytest.mark.slow
def test_cli_drive_plan_defaults_to_the_forecaster_correcting_the_shipped_policy():
    cmd = [sys.executable, "-c", "import sys; from pfp_rl.cli import main; sys.exit(main())", "drive",
           "--policy", "plan", "--scenario", "roundabout", "--episodes", "1", "--max-steps", "2"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=180, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr
    assert "shipped model checkpoint" in proc.stdout and "cpu.pt" in proc.stdout
    assert "shipped policy checkpoint" in proc.stdout and "cpu_policy.pt" in proc.stdout
    assert "| plan | roundabout |" in proc.stdout


def test_a_prior_at_another_image_size_is_refused(checkpoint):
    from pfp_rl.study import default_checkpoint

    with pytest.raises(ValueError, match=r"prior sees \(32, 32\) px .* world model \(64, 64\) px"):
        drive("plan", checkpoint=default_checkpoint("model"), prior=checkpoint, scenario="highway", episodes=1, max_steps=1)


def test_the_planner_can_imagine_the_cars_moving(tmp_path, checkpoint):
    config = PFPConfig.preset("debug").replace(decoder={"present_path": "warp", "pinned_class": 4, "odometry": True,
                                                        "vehicle_motion": True})
    torch.manual_seed(0)
    path = save_checkpoint(tmp_path / "tracking.pt", model=build_model(config), rng=False)
    results = drive("plan", checkpoint=path, prior=checkpoint, scenario="intersection", episodes=1, max_steps=2,
                    num_candidates=6, top_k=2, optim_steps=1, vehicle_motion=True)
    assert results[0].steps == 2


def test_cli_drive_vehicle_motion_needs_the_planner(checkpoint, capsys):
    from pfp_rl.cli import main

    assert main(["drive", "--policy", "imitation", "--checkpoint", str(checkpoint), "--vehicle-motion"]) == 2
    assert "--vehicle-motion is how a planner imagines the other cars" in capsys.readouterr().err


def test_a_planned_episode_drives_the_same_alone_or_in_a_run(tmp_path, checkpoint):
    config = PFPConfig.preset("debug").replace(decoder={"present_path": "warp", "pinned_class": 4, "odometry": True})
    torch.manual_seed(0)
    path = save_checkpoint(tmp_path / "forecaster.pt", model=build_model(config), rng=False)
    options = dict(checkpoint=path, prior=None, scenario="intersection", max_steps=4, num_candidates=6, top_k=2,
                   optim_steps=1)
    run = drive("plan", episodes=2, seed=3, **options)
    alone = drive("plan", episodes=1, seed=4, **options)
    assert (run[1].steps, run[1].reward, run[1].distance) == (alone[0].steps, alone[0].reward, alone[0].distance)
    again = drive("plan", episodes=1, seed=4, **options)
    assert again[0].reward == alone[0].reward
