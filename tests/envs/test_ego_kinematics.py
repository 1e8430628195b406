"""EgoKinematics: the recorded speed and steering an action gives over a frame, by hand and against highway-env."""
from __future__ import annotations

import math

import pytest
import torch

from pfp_rl import keys
from pfp_rl.envs.ego_kinematics import EgoKinematics
from pfp_rl.envs.highway import make_highway_env


def test_hand_computed_frame():
    # a = lmap(-0.5, (-5, 5)) = -2.5 m/s^2 over 3 ticks at 15 Hz: speeds 9.8333, 9.6667, 9.5 after each tick
    speed, steering, following = EgoKinematics(frame_rate=5, ticks=3)(torch.tensor([[-0.5, -1.0]]), torch.tensor([[10.0]]))
    assert float(speed) == pytest.approx((9.8333333 + 9.6666667 + 9.5) / 3)
    assert float(steering) == pytest.approx(-math.pi / 4)
    assert float(following) == pytest.approx(9.5)


def test_steering_is_zero_below_the_recorded_speed_floor_and_actions_are_clipped():
    kinematics = EgoKinematics()
    speed, steering, _ = kinematics(torch.tensor([[0.0, 1.0], [3.0, 3.0]]), torch.tensor([[0.5], [0.5]]))
    assert steering[0].item() == 0.0  # 0.5 m/s: below 1 m/s the expert records no steering
    assert steering[1].item() == pytest.approx(math.pi / 4)  # clipped to a = 1, and 0.5 + 5 * 4 / 30 > 1 m/s
    assert speed[1].item() == pytest.approx(0.5 + 1.0 * 4 / 6)


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match=r"action \[\*, 2\] and speed \[\*, 1\]"):
        EgoKinematics()(torch.zeros(3, 2), torch.zeros(2, 1))


@pytest.mark.parametrize("action", [(0.6, 0.1), (-0.8, -0.3)])
def test_it_predicts_what_the_real_env_records(action):
    env = make_highway_env("highway", image_size=(32, 32), expert=False, command="straight", seed=3)
    kinematics = EgoKinematics.from_env(env)
    assert kinematics.ticks == env.session.env.unwrapped.config["simulation_frequency"] // env.session.frame_rate
    td = env.reset()
    speed = td[keys.SPEED].clone()
    a = torch.tensor(action)
    for _ in range(3):
        td = env.step(td.set(keys.ACTION, a))
        recorded, steering, speed = kinematics(a, speed)
        assert td["next", "transition", keys.SPEED].item() == pytest.approx(recorded.item(), abs=1e-4)
        assert td["next", "transition", keys.STEERING].item() == pytest.approx(steering.item(), abs=1e-5)
        assert td["next", keys.SPEED].item() == pytest.approx(speed.item(), abs=1e-4)
        td = td["next"]
