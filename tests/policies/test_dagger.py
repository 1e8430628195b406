"""DAgger: hand-overs between policy and expert, take-over episodes on disk, and control-head fine-tuning."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from pfp_rl import keys
from pfp_rl.config import PFPConfig
from pfp_rl.data.dataset import collect_expert_data, load_expert_data
from pfp_rl.envs.bev import BEVSpec
from pfp_rl.envs.expert import ExpertVehicle, RecordedVehicle
from pfp_rl.envs.scenarios import DrivingSession
from pfp_rl.models import build_model
from pfp_rl.policies.dagger import DaggerSettings, expert_runs, split_takeovers
from pfp_rl.policies.imitation_training import fit_control_head, with_new_control_head
from pfp_rl.training.checkpoint import load_model, save_checkpoint

CFG = PFPConfig.preset("debug")
SIZE = tuple(CFG.data.image_size)
T, N_C = CFG.data.past_frames, CFG.data.control_horizon


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "model.pt", model=build_model(CFG), rng=False)


@pytest.fixture(scope="module")
def dagger_data(tmp_path_factory, checkpoint):
    path = tmp_path_factory.mktemp("dagger") / "intersection"
    settings = DaggerSettings(str(checkpoint), policy_frames=(2, 4), expert_frames=N_C + 1)
    collect_expert_data(path, "intersection", 2, seed=3, image_size=SIZE, duration=6, progress=False, dagger=settings)
    return path


def test_expert_runs_by_hand():
    assert expert_runs(torch.tensor([False, True, True, False, True])) == [(1, 3), (4, 5)]
    assert expert_runs(torch.tensor([True, True])) == [(0, 2)] and expert_runs(torch.tensor([False])) == []


def test_split_takeovers_keeps_the_context_and_ends_each_episode():
    s = 12
    frames = TensorDict({"t": torch.arange(s), keys.NEXT: {keys.DONE: torch.zeros(s, 1, dtype=torch.bool),
                                                          keys.TRUNCATED: torch.zeros(s, 1, dtype=torch.bool)}},
                        batch_size=[s])
    by_expert = torch.tensor([0, 0, 0, 1, 1, 1, 1, 0, 0, 1, 1, 0]).bool()
    chunks = split_takeovers(frames, by_expert, past_frames=3, min_frames=4)
    # run [3, 7) with 2 context frames; run [9, 11) has 4 frames with its context, kept; min_frames 5 drops it
    assert [c["t"].tolist() for c in chunks] == [[1, 2, 3, 4, 5, 6], [7, 8, 9, 10]]
    assert all(bool(c[keys.NEXT, keys.DONE][-1]) and bool(c[keys.NEXT, keys.TRUNCATED][-1]) for c in chunks)
    assert not bool(chunks[0][keys.NEXT, keys.DONE][:-1].any())
    assert len(split_takeovers(frames, by_expert, past_frames=3, min_frames=5)) == 1


def test_hand_over_keeps_the_ego_state_and_the_route():
    session = DrivingSession("intersection", BEVSpec((16, 16), 0.75), expert=False, command="left")
    session.reset(0)
    for _ in range(6):
        session.step(np.array([0.3, 0.0], np.float32))
    ego = session.ego
    state = (ego.position.copy(), ego.heading, ego.speed)
    session.hand_over(True)
    expert = session.ego
    assert isinstance(expert, ExpertVehicle) and expert is session.env.unwrapped.road.vehicles[
        session.env.unwrapped.road.vehicles.index(expert)]
    assert np.allclose(expert.position, state[0]) and expert.heading == state[1] and expert.speed == state[2]
    assert expert.route[-1][1] == "o1" and expert.command == 1  # the left route from where the ego is
    assert expert.target_speed == session.target_speed
    past, *_ = session.step(np.array([-1.0, 1.0], np.float32))  # the expert ignores the action it is given
    assert not np.allclose(past["action"], [-1.0, 1.0])
    session.hand_over(False)
    assert isinstance(session.ego, RecordedVehicle) and session.ego.command == 1
    session.reset(1)
    assert session.expert is False and isinstance(session.ego, RecordedVehicle)


def test_nearest_vehicle_is_the_distance_to_the_closest_other_vehicle():
    session = DrivingSession("intersection", BEVSpec((16, 16), 0.75), expert=False, command="left")
    session.reset(0)
    road, ego = session.env.unwrapped.road, session.ego
    others = [v for v in road.vehicles if v is not ego]
    assert others, "the intersection has traffic at reset"
    expected = min(np.hypot(*(np.asarray(v.position) - ego.position)) for v in others)
    assert session.nearest_vehicle() == pytest.approx(expected)
    road.vehicles[:] = [ego]
    assert session.nearest_vehicle() == float("inf")


def test_takeover_radius_is_validated_and_recorded_only_when_set():
    with pytest.raises(ValueError, match="takeover_radius"):
        DaggerSettings("ckpt", takeover_radius=0.0)
    assert "takeover_radius" not in DaggerSettings("ckpt").manifest()  # older datasets still append
    assert DaggerSettings("ckpt", takeover_radius=15.0).manifest()["takeover_radius"] == 15.0


def test_a_vehicle_within_the_takeover_radius_hands_the_ego_to_the_expert(checkpoint):
    from pfp_rl.policies.dagger import collect_dagger_episode

    def takeovers(radius):
        settings = DaggerSettings(str(checkpoint), policy_frames=(12, 12), expert_frames=N_C + 1,
                                  takeover_radius=radius)
        return len(collect_dagger_episode("intersection", 3, settings=settings, image_size=SIZE, duration=8))

    # 40 frames: with a radius no vehicle is ever outside, the policy drives one frame before each
    # take-over instead of 12
    assert takeovers(1e6) > takeovers(None) + 1


def test_dagger_collection_stores_takeovers_with_expert_controls(dagger_data, checkpoint):
    buffer, manifest = load_expert_data(dagger_data)
    assert manifest["dagger"] == {"checkpoint": str(checkpoint), "policy_frames": [2, 4], "expert_frames": N_C + 1}
    assert manifest["seeds"] == [3, 4] and manifest["episodes"] >= 2
    lengths = manifest["episode_lengths"]
    assert all(T + N_C - 1 <= n <= T - 1 + N_C + 1 for n in lengths), lengths
    frames = buffer.storage.get(slice(0, manifest["frames"]))
    assert frames.get(keys.EPISODE).unique().numel() == len(lengths)
    assert keys.CONTROL not in frames.keys() and "is_init" not in frames.keys()  # the expert data's layout


def test_dagger_and_expert_data_do_not_mix_in_one_folder(dagger_data, tmp_path):
    with pytest.raises(ValueError, match="settings differ"):
        collect_expert_data(dagger_data, "intersection", 1, seed=50, image_size=SIZE, duration=2, progress=False)


def test_dagger_policy_of_another_resolution_is_refused_before_collecting(checkpoint, tmp_path):
    with pytest.raises(ValueError, match="--resolution"):
        collect_expert_data(tmp_path / "d", "intersection", 1, image_size=(16, 16), progress=False,
                            dagger=DaggerSettings(str(checkpoint)))
    assert not (tmp_path / "d").exists()
    with pytest.raises(ValueError, match="policy_frames"):
        DaggerSettings(str(checkpoint), policy_frames=(4, 2))


def test_fit_control_head_lowers_the_loss_and_changes_nothing_else(dagger_data, checkpoint):
    model = load_model(checkpoint)
    before = {name: {k: v.clone() for k, v in part.state_dict().items()} for name, part in model.parts.items()}
    result = fit_control_head(model, [dagger_data], steps=30, batch_size=4, lr=3e-3, eval_data=[dagger_data],
                              eval_sequences=8, progress=False)
    assert result.train_loss_end < result.train_loss_start and result.heldout_loss_after < result.heldout_loss_before
    for name, part in model.parts.items():
        same = all(torch.equal(before[name][k], v) for k, v in part.state_dict().items())
        assert same != (name == "control"), f"{name} {'unchanged' if same else 'changed'}"
    assert all(p.requires_grad for p in model.parts["control"].parameters())
    assert all(p.requires_grad for p in model.parts["predictor"].parameters())  # restored, not left frozen


def test_a_control_head_with_the_speed_input_learns_from_the_windows_speeds(dagger_data, checkpoint):
    model = with_new_control_head(load_model(checkpoint), speed_input=True)
    result = fit_control_head(model, [dagger_data], steps=30, batch_size=4, lr=3e-3, eval_data=[dagger_data],
                              eval_sequences=8, progress=False)
    assert result.train_loss_end < result.train_loss_start and result.heldout_loss_after < result.heldout_loss_before
    assert keys.SPEED in model.control_actor().in_keys


@pytest.mark.slow
def test_cli_collect_dagger_then_imitate(checkpoint, tmp_path, run_cli):
    data = tmp_path / "dagger"
    proc = run_cli("collect", "--scenario", "roundabout", "--episodes", "1", "--duration", "4",
                   "--resolution", f"{SIZE[0]}x{SIZE[1]}", "--dagger", str(checkpoint), "--expert-frames",
                   str(N_C + 1), "--out", str(data), "--no-progress")
    assert proc.returncode == 0, proc.stderr
    proc = run_cli("imitate", "--checkpoint", str(checkpoint), "--data", str(data), "--steps", "3",
                   "--batch-size", "2", "--out", str(tmp_path / "run"), "--no-progress")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["steps"] == 3 and load_model(summary["checkpoint"]).config == CFG
    proc = run_cli("imitate", "--checkpoint", str(checkpoint), "--data", str(data), "--steps", "2",
                   "--set", "control.pool_size=2", "--out", str(tmp_path / "grid"), "--no-progress")
    assert proc.returncode == 0, proc.stderr
    assert load_model(tmp_path / "grid" / "checkpoints" / "latest.pt").config.control.pool_size == 2
    proc = run_cli("imitate", "--checkpoint", str(checkpoint), "--data", str(data), "--steps", "2",
                   "--set", "future.layers=1", "--out", str(tmp_path / "bad"))
    assert proc.returncode == 2 and "control head only" in proc.stderr


def test_a_new_control_head_keeps_the_world_model(checkpoint):
    model = load_model(checkpoint)
    grid = with_new_control_head(model, pool_size=2)
    assert grid.config.control.pool_size == 2 and grid.config.replace(control={"pool_size": 1}) == model.config
    for name, part in model.parts.items():
        if name != "control":
            new = grid.parts[name].state_dict()
            assert all(torch.equal(v, new[k]) for k, v in part.state_dict().items()), name
    assert grid.parts["control"].trunk[0].in_features == 4 * model.parts["control"].trunk[0].in_features
    assert not model.perception_frozen and not grid.perception_frozen
    model.freeze_perception()
    assert model.perception_frozen and with_new_control_head(model, pool_size=2).perception_frozen
