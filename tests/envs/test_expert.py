"""Commandable expert: routes, lane changes, refusals and the per-frame control record."""
from __future__ import annotations

import numpy as np
import pytest

from pfp_rl.envs.bev import BEVSpec
from pfp_rl.envs.expert import (
    COMMANDS, LEFT, RIGHT, STRAIGHT, U_TURN, RecordedVehicle, command_index, normalised_action,
)
from pfp_rl.envs.scenarios import DrivingSession, make_gym_env


def _run(scenario: str, command, frames: int, seed: int = 0):
    session = DrivingSession(scenario, BEVSpec((16, 16), 1.0), command=command)
    records = [session.reset(seed)]
    pasts = []
    for _ in range(frames):
        past, record, _, terminated, truncated = session.step(None)
        pasts.append(past)
        records.append(record)
        if terminated or truncated:
            break
    return session, records, pasts


def test_commands_contract():
    assert COMMANDS == ("straight", "left", "right", "u_turn")
    assert command_index("left") == LEFT and command_index(2) == RIGHT
    with pytest.raises(ValueError, match=r"Unknown command 'back'; expected one of \('straight'"):
        command_index("back")


@pytest.mark.parametrize("command, exit_node, sign", [("left", "o1", -1), ("right", "o3", 1), ("straight", "o2", 0)])
def test_intersection_routes_follow_the_command(command, exit_node, sign):
    session, records, pasts = _run("intersection", command, 70)
    assert session.ego.route[-1][1] == exit_node
    assert {r["manoeuvre"] for r in records} == {command_index(command)}
    assert not any(r["command_refused"] for r in records)
    steer = np.array([p["steering"] for p in pasts])
    if sign:  # highway-env's y axis points down the screen: a left turn steers negative
        assert np.sign(steer[np.abs(steer) > 0.05].mean()) == sign
    else:
        assert np.abs(steer).max() < 0.05


def test_roundabout_exit_and_refusal_after_entry():
    session, records, _ = _run("roundabout", "right", 5)
    assert session.ego.route[-1][1] == "exs" and records[-1]["manoeuvre"] == RIGHT
    for _ in range(15):  # drive into the ring: a new exit can no longer be chosen
        session.step(None)
    assert session.issue("u_turn") is False
    _, record, *_ = session.step(None)
    assert record["command_refused"] and record["command"] == U_TURN and record["manoeuvre"] == RIGHT


def test_u_turn_at_intersection_is_refused_not_a_crash():
    session, _, _ = _run("intersection", "straight", 1)
    assert session.issue("u_turn") is False
    _, record, *_ = session.step(None)
    assert record["command_refused"] and record["manoeuvre"] == STRAIGHT


def test_highway_lane_change_then_refusal_at_the_leftmost_lane():
    session = DrivingSession("highway", BEVSpec((16, 16), 1.0), command="left")
    session.reset(0)
    lanes, refused = [session.ego.lane_index[2]], False
    for _ in range(60):
        _, record, _, terminated, truncated = session.step(None)
        lanes.append(session.ego.lane_index[2])
        if record["command_refused"] and session.ego.lane_index[2] == 0:
            refused = True
            assert record["manoeuvre"] == STRAIGHT and record["command"] == LEFT
            break
        if terminated or truncated:
            break
    assert min(lanes) == 0 and (lanes[0] == 0 or min(lanes) < lanes[0]), lanes
    assert refused, "a left change from the leftmost lane must be recorded as refused"


def test_frame_stats_average_ticks_and_zero_steering_when_slow():
    env = make_gym_env("highway")
    env.reset(seed=0)
    road = env.unwrapped.road
    ego = RecordedVehicle(road, np.array([10.0, 4.0]), heading=0.0, speed=0.5)
    ego._reset_stats()
    for steer in (0.1, 0.3):
        ego.act({"steering": steer, "acceleration": 0.0})
        ego.step(0.1)
    assert ego.pop_frame_stats()["steering"] == 0.0, "steering is zeroed below 1 m/s"
    ego.speed = 10.0
    for steer in (0.1, 0.3):
        ego.act({"steering": steer, "acceleration": 1.0})
        ego.step(0.1)
    stats = ego.pop_frame_stats()
    assert stats["steering"] == pytest.approx(0.2) and stats["acceleration"] == pytest.approx(1.0)


def test_normalised_action_matches_continuous_action_ranges():
    assert np.allclose(normalised_action(2.5, np.pi / 8), [0.5, 0.5])
    assert np.allclose(normalised_action(-6.0, np.pi / 3), [-1.0, 1.0]), "clipped like ContinuousAction"
    # an asymmetric range: its ends map to -1 and 1, its middle to 0 (the inverse of highway-env's lmap)
    assert np.allclose(normalised_action(-4.0, 0.0, acceleration_range=(-10.0, 2.0)), [0.0, 0.0])
    assert np.allclose(normalised_action(2.0, -0.5, acceleration_range=(-10.0, 2.0), steering_range=(-0.5, 0.5)),
                       [1.0, -1.0])


def test_a_session_reads_its_action_ranges_from_the_env():
    session = DrivingSession("highway", BEVSpec((16, 16), 1.0))
    assert session.action_ranges == {"acceleration_range": (-5.0, 5.0), "steering_range": (-np.pi / 4, np.pi / 4)}


def test_the_expert_leaves_the_ring_by_its_exit_instead_of_braking_and_reversing():
    # seed 118: the ego reaches its exit on the ring's inner lane. highway-env's IDM measured the exit road's car
    # (60 m ahead) along the ring, braked at -6 m/s^2 and drove backwards to -22 m/s before the episode ended.
    session, records, pasts = _run("roundabout", None, 54, seed=118)
    speeds = np.array([p["speed"] for p in pasts])
    assert speeds.min() >= 0.0
    assert session.ego.lane_index[:2] == ("exs", "exr") and speeds[-5:].min() > 6.0


def test_the_expert_brakes_to_a_standstill_and_not_beyond():
    session, _, _ = _run("intersection", "straight", 1)
    ego, dt = session.ego, 1 / session.env.unwrapped.config["simulation_frequency"]
    ego.speed = 0.2
    ego.action = {"acceleration": -6.0, "steering": 0.0}
    ego.step(dt)  # -6 m/s^2 over one tick would reach -0.2 m/s
    assert ego.speed == pytest.approx(0.0, abs=1e-9) and ego.action["acceleration"] == pytest.approx(-0.2 / dt)
