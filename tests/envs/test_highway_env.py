"""The torchrl env: specs, Collector with any policy, expert mode, determinism, bad input."""
from __future__ import annotations

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs.utils import check_env_specs

from pfp_rl import keys
from pfp_rl.envs.highway import driving_session, frames_from_transitions, make_highway_env


@pytest.mark.parametrize("expert", [False, True])
def test_env_specs(expert):
    env = make_highway_env("intersection", image_size=(16, 16), expert=expert, seed=0)
    check_env_specs(env, seed=0)
    assert env.action_spec.shape == (2,) and (env.action_spec.space.low == -1).all()


def test_collector_with_random_policy_collects_expert_data():
    env = make_highway_env("roundabout", image_size=(16, 16), expert=True, seed=3)
    collector = Collector(env, None, frames_per_batch=8, total_frames=8)
    batch = frames_from_transitions(next(iter(collector)))
    collector.shutdown()
    assert batch.batch_size == (8,)
    assert batch[keys.FLOW].shape == (8, 2, 16, 16) and batch[keys.FLOW_VALID].float().mean() > 0.9
    # The applied action is the expert's: its acceleration, normalised by ContinuousAction's 5 m/s^2.
    expected = (batch[keys.ACCELERATION][:, 0] / 5).clamp(-1, 1)
    assert torch.allclose(batch[keys.ACTION][:, 0], expected, atol=1e-5)
    assert batch[keys.SEGMENTATION].dtype == torch.int64 and batch[keys.PIXELS].dtype == torch.uint8


def test_policy_action_drives_the_ego():
    env = make_highway_env("highway", image_size=(16, 16), seed=0)
    td = env.reset()
    speeds = []
    for _ in range(4):
        td["action"] = torch.tensor([1.0, 0.0])
        td = env.step(td)
        speeds.append(td["next", "transition", "speed"].item())
        td = td["next"]
    assert speeds[-1] > speeds[0] + 1.0, speeds
    assert torch.allclose(td["transition", "action"], torch.tensor([1.0, 0.0]))


def test_same_seed_gives_identical_rollouts():
    # The expert ignores the rollout's random actions: frames_from_transitions keeps the applied ones.
    runs = [frames_from_transitions(make_highway_env("intersection", image_size=(16, 16), expert=True, seed=7)
                                    .rollout(6)) for _ in range(2)]
    assert (runs[0] == runs[1]).all()
    other = make_highway_env("intersection", image_size=(16, 16), expert=True, seed=8).rollout(6)
    assert not torch.equal(runs[0][keys.PIXELS], other[keys.PIXELS])


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(scenario="parking"), ValueError, r"Unknown scenario 'parking'; expected one of \('highway'"),
        (dict(scenario="intersection", frame_rate=4), ValueError, r"frame_rate=4 does not divide .* 15 Hz.*\(1, 3, 5, 15\)"),
        (dict(scenario="highway", image_size=(4, 4)), ValueError, r"image_size must be \(H, W\)"),
        (dict(scenario="highway", command="reverse"), ValueError, r"Unknown command 'reverse'"),
    ],
)
def test_bad_input_is_explained(kwargs, error, match):
    with pytest.raises(error, match=match):
        make_highway_env(**kwargs)


def test_impossible_command_is_recorded_not_raised():
    env = make_highway_env("intersection", image_size=(16, 16), expert=True, seed=0)
    td = env.reset()
    assert env.issue_command("u_turn") is False
    td = env.rand_step(td)
    assert td["next", "command_refused"].item() and td["next", "command"].item() == 3


def test_driving_session_is_found_through_a_transformed_env_and_is_none_elsewhere():
    from torchrl.envs import InitTracker, TransformedEnv

    from pfp_rl.config import PFPConfig
    from pfp_rl.envs.world_model import PFPWorldModelEnv
    from pfp_rl.models import build_model

    env = make_highway_env("intersection", image_size=(16, 16), seed=0)
    assert driving_session(env) is env.session
    assert driving_session(TransformedEnv(env, InitTracker())) is env.session
    assert driving_session(PFPWorldModelEnv(build_model(PFPConfig.preset("debug")))) is None
