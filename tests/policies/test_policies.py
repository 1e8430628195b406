"""Policies: the control -> action mapping, the frame history, and runs on the real highway env."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer

from pfp_rl import keys
from pfp_rl.config import PFPConfig
from pfp_rl.envs.highway import make_highway_env
from pfp_rl.models import build_model
from pfp_rl.policies import (
    FrameHistory,
    ImitationPolicy,
    PlanningPolicy,
    action_ranges,
    controls_to_action,
    p_control_constants,
    with_init_tracker,
)

CFG = PFPConfig.preset("debug").replace(future={"action_conditioning": True})
SIZE = CFG.data.image_size


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return build_model(CFG).eval()


def _env(seed: int = 0):
    # command="straight": a policy-driven highway ego without a fixed command trips the random navigator
    # (RecordedVehicle has no `refused`, see the report); lane keeping is what we test here anyway.
    return with_init_tracker(make_highway_env("highway", image_size=SIZE, seed=seed, command="straight"))


def test_controls_to_action_by_hand():
    one = lambda x: torch.tensor([[x]])  # noqa: E731
    # steering pi/8 rad is half of highway-env's pi/4 range; P-control: 2 m/s^2 of a 5 m/s^2 range
    action = controls_to_action(one(10.0), one(1.0), one(math.pi / 8), current_speed=one(9.0))
    torch.testing.assert_close(action, torch.tensor([[0.4, 0.5]]))
    # "predicted": 1 m/s per frame at 5 Hz is 5 m/s^2, the top of the range; steering saturates
    action = controls_to_action(one(10.0), one(1.0), one(2.0), mode="predicted", frame_rate=5)
    torch.testing.assert_close(action, torch.tensor([[1.0, 1.0]]))
    # an asymmetric range maps its ends to -1 and 1 (inverse of highway-env's lmap)
    action = controls_to_action(one(0.0), one(0.0), one(0.0), current_speed=one(10.0), speed_gain=1.0,
                                acceleration_range=(-10.0, 2.0))
    torch.testing.assert_close(action[..., :1], torch.tensor([[-1.0]]))
    with pytest.raises(ValueError, match="acceleration mode"):
        controls_to_action(one(0.0), one(0.0), one(0.0), mode="bang_bang")


def test_p_controller_constants_follow_the_control_horizon_and_frame_rate(model):
    # N_c = 5 at 5 Hz: look 4 frames ahead, close the speed error in those 4 frames (0.8 s)
    assert p_control_constants(5, 5) == {"speed_gain": 1.25, "lookahead": 4.0}
    assert p_control_constants(1, 10) == {"speed_gain": 10.0, "lookahead": 1.0}
    one = lambda x: torch.tensor([[x]])  # noqa: E731
    # by hand: a = 0.2 m/s per frame * 5 Hz + (10 - 9) m/s * 5 Hz / 4 = 2.25 m/s^2, 0.45 of the 5 m/s^2 range
    action = controls_to_action(one(10.0), one(0.2), one(0.0), current_speed=one(9.0), **p_control_constants(5, 5))
    torch.testing.assert_close(action, torch.tensor([[0.45, 0.0]]))
    policy = ImitationPolicy.for_env(model, _env())
    expected = p_control_constants(CFG.data.control_horizon, 5)
    assert {k: policy.mapping[k] for k in expected} == expected
    with pytest.raises(ValueError, match="control_horizon"):
        p_control_constants(0, 5)


def test_action_ranges_come_from_the_highway_env():
    ranges = action_ranges(_env())
    assert ranges["acceleration_range"] == (-5.0, 5.0)
    assert ranges["steering_range"] == pytest.approx((-math.pi / 4, math.pi / 4))
    assert ranges["frame_rate"] == 5
    assert ranges["speed_range"] == (0.0, 30.0)  # highway-v0's lanes: 30 m/s
    junction = make_highway_env("intersection", image_size=SIZE)
    assert action_ranges(junction)["speed_range"] == (0.0, 10.0)


def test_the_p_controller_steers_towards_a_speed_within_the_speed_range(model):
    one = lambda x: torch.tensor([[x]])  # noqa: E731
    constants = p_control_constants(5, 5)  # gain 1.25 /s, 4 frames ahead
    # the head's line reaches 9 + 4 * 1 = 13 m/s; the limit is 10: a = 1.25 * (10 - 9) = 1.25 m/s^2, 0.25 of the range
    action = controls_to_action(one(9.0), one(1.0), one(0.0), current_speed=one(9.0), speed_range=(0.0, 10.0), **constants)
    torch.testing.assert_close(action, torch.tensor([[0.25, 0.0]]))
    unbounded = controls_to_action(one(9.0), one(1.0), one(0.0), current_speed=one(9.0), **constants)
    torch.testing.assert_close(unbounded, torch.tensor([[1.0, 0.0]]))  # 5 m/s^2, the top of the range
    # a line into reverse (0 - 4 * 0.5 = -2 m/s) stops at 0: brake from 0.5 m/s, and no push backwards once stopped
    action = controls_to_action(one(0.0), one(-0.5), one(0.0), current_speed=one(0.5), speed_range=(0.0, 10.0), **constants)
    torch.testing.assert_close(action[..., :1], torch.tensor([[-0.125]]))
    action = controls_to_action(one(0.0), one(-0.5), one(0.0), current_speed=one(0.0), speed_range=(0.0, 10.0), **constants)
    torch.testing.assert_close(action[..., :1], torch.tensor([[0.0]]))
    # a policy for the env bounds its speed by the env's; the bound must be a range
    assert ImitationPolicy.for_env(model, _env()).mapping["speed_range"] == (0.0, 30.0)
    assert ImitationPolicy(model).mapping["speed_range"] is None
    with pytest.raises(ValueError, match="speed_range"):
        ImitationPolicy(model, speed_range=(5.0, 5.0))


def test_frame_history_repeats_the_first_frame_and_restarts_per_env():
    history = FrameHistory(3)
    frame = lambda v: torch.full((2, 1, 1, 1), float(v))  # noqa: E731  batch of 2 envs
    out = history.update(frame(1), torch.ones(2, 1, dtype=torch.bool))
    assert out.shape == (2, 3, 1, 1, 1) and out.flatten(1).tolist() == [[1, 1, 1]] * 2
    history.update(frame(2), torch.zeros(2, 1, dtype=torch.bool))
    out = history.update(frame(3), torch.tensor([[False], [True]]))
    assert out.flatten(1).tolist() == [[1, 2, 3], [3, 3, 3]]


def test_imitation_policy_runs_in_a_collector_on_the_highway_env(model):
    buffer = ReplayBuffer(storage=LazyTensorStorage(16))
    policy = ImitationPolicy.for_env(model, _env())
    collector = Collector(_env, policy, frames_per_batch=4, total_frames=8, replay_buffer=buffer)
    for _ in collector:
        pass
    collector.shutdown()
    data = buffer[:]
    assert len(buffer) == 8
    assert data[keys.ACTION].shape == (8, 2) and bool((data[keys.ACTION].abs() <= 1).all())
    assert data[keys.CONTROL_STEERING].shape == (8, 1)


def test_imitation_policy_errors_say_what_to_pass(model):
    policy = ImitationPolicy(model)
    pixels = torch.zeros(3, *SIZE, dtype=torch.uint8)
    with pytest.raises(ValueError, match="InitTracker"):
        policy(TensorDict({keys.PIXELS: pixels, keys.COMMAND: torch.tensor(0)}))
    with pytest.raises(ValueError, match="image_size"):
        policy(TensorDict({keys.PIXELS: torch.zeros(3, 8, 8, dtype=torch.uint8), "is_init": torch.ones(1, dtype=torch.bool)}))
    with pytest.raises(ValueError, match="'command'"):
        policy(TensorDict({keys.PIXELS: pixels, "is_init": torch.ones(1, dtype=torch.bool)}))


def test_imitation_policy_over_a_batch_of_envs(model):
    policy = ImitationPolicy(model)
    td = TensorDict({keys.PIXELS: torch.zeros(4, 3, *SIZE, dtype=torch.uint8), keys.COMMAND: torch.arange(4),
                     "is_init": torch.ones(4, 1, dtype=torch.bool), keys.SPEED: torch.full((4, 1), 20.0)},
                    batch_size=[4])
    out = policy(td)
    assert out[keys.ACTION].shape == (4, 2)
    assert not torch.allclose(out[keys.CONTROL_SPEED][0], out[keys.CONTROL_SPEED][1])  # a branch per command


def test_imitation_policy_with_a_speed_input_reads_the_env_speed(model):
    from pfp_rl.policies.imitation_training import with_new_control_head

    policy = ImitationPolicy(with_new_control_head(model, speed_input=True))
    td = TensorDict({keys.PIXELS: torch.zeros(2, 3, *SIZE, dtype=torch.uint8), keys.COMMAND: torch.zeros(2, dtype=torch.int64),
                     "is_init": torch.ones(2, 1, dtype=torch.bool), keys.SPEED: torch.tensor([[5.0], [30.0]])},
                    batch_size=[2])
    out = policy(td.clone())
    assert not torch.allclose(out[keys.CONTROL_SPEED][0], out[keys.CONTROL_SPEED][1])  # same frames, other speeds
    with pytest.raises(ValueError, match="needs 'speed'"):
        policy(td.exclude(keys.SPEED))


@pytest.mark.parametrize("planner", ["cem", "mppi"])
def test_planning_policy_drives_the_highway_env(model, planner):
    policy = PlanningPolicy(model, planner=planner, horizon=2, optim_steps=1, num_candidates=6, top_k=2)
    out = _env().rollout(2, policy, break_when_any_done=False)
    assert out[keys.ACTION].shape == (2, 2) and bool((out[keys.ACTION].abs() <= 1).all())


def test_planning_needs_an_action_conditioned_model():
    with pytest.raises(ValueError, match="action_conditioning=True"):
        PlanningPolicy(build_model("debug"))
    with pytest.raises(ValueError, match="top_k"):
        PlanningPolicy(build_model(CFG), num_candidates=4, top_k=5)
