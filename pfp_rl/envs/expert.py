"""A commandable expert ego driver on highway-env's IDM/MOBIL vehicles, and what it records.

The expert is an ``IDMVehicle`` (gap keeping, yielding at regulated intersections) that changes lane
only on command, after MOBIL's safety check for the new follower. Routes at intersections and
roundabouts are chosen by command. Each frame records the speed, steering and acceleration actually
applied, averaged over the frame's simulation ticks (raw steering saturates near 0 m/s because the
controller divides by the speed, so it is zeroed below 1 m/s), the command issued, the manoeuvre
executed, and whether the command was refused.

Command indices (``COMMANDS``): highway: straight = lane keep, left/right = lane change;
intersection: straight / left / right routes; roundabout: right = first exit, straight = opposite
exit, left = third exit, u_turn = back where it came from. A command that cannot be done where it is
issued (no lane on that side, unsafe gap, a route after the junction, a u-turn at an intersection)
is recorded as refused and the expert carries on with its current manoeuvre.

Examples:
    >>> import gymnasium as gym, highway_env
    >>> env = gym.make("highway-fast-v0"); _ = env.reset(seed=0)
    >>> ego = install_ego(env.unwrapped, kind="highway", expert=True)
    >>> ego.issue("left") in (True, False)
    True
"""
from __future__ import annotations

import numpy as np
from highway_env import utils
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

COMMANDS: tuple[str, ...] = ("straight", "left", "right", "u_turn")
STRAIGHT, LEFT, RIGHT, U_TURN = range(len(COMMANDS))
# highway-env ContinuousAction's default ranges (m/s^2, rad; highway_env/envs/common/action.py, checked in
# 1.12.1): how an applied control maps to the env's [-1, 1] action. Sessions read their env's own.
ACCELERATION_RANGE: tuple[float, float] = (-5.0, 5.0)
STEERING_RANGE: tuple[float, float] = (-np.pi / 4, np.pi / 4)
MIN_STEERING_SPEED = 1.0
# Route destinations per command, from the ego's start ("o0" at intersections, south at roundabouts).
INTERSECTION_ROUTES = {STRAIGHT: "o2", LEFT: "o1", RIGHT: "o3"}
ROUNDABOUT_ROUTES = {RIGHT: "exs", STRAIGHT: "nxs", LEFT: "wxs", U_TURN: "sxs"}


def command_index(command: int | str) -> int:
    """Index of a command given by name or index; raises with the valid choices."""
    if isinstance(command, str) and command in COMMANDS:
        return COMMANDS.index(command)
    if isinstance(command, (int, np.integer)) and 0 <= command < len(COMMANDS):
        return int(command)
    raise ValueError(f"Unknown command {command!r}; expected one of {COMMANDS} or an index 0..{len(COMMANDS) - 1}.")


class _FrameStats:
    """Accumulates the controls applied at each simulation tick, read once per frame."""

    def _reset_stats(self) -> None:
        self._ticks, self._speed, self._steer, self._acc = 0, 0.0, 0.0, 0.0

    def step(self, dt: float) -> None:
        super().step(dt)  # clip_actions() inside leaves the applied values in self.action
        if not hasattr(self, "_ticks"):
            self._reset_stats()
        self._ticks += 1
        self._speed += float(self.speed)
        self._steer += float(self.action.get("steering", 0.0))
        self._acc += float(self.action.get("acceleration", 0.0))

    def pop_frame_stats(self) -> dict[str, float]:
        """Mean speed (m/s), steering (rad) and acceleration (m/s^2) since the last call."""
        n = max(getattr(self, "_ticks", 0), 1)
        speed = getattr(self, "_speed", float(self.speed)) / n if getattr(self, "_ticks", 0) else float(self.speed)
        steer = getattr(self, "_steer", 0.0) / n
        acc = getattr(self, "_acc", 0.0) / n
        self._reset_stats()
        return {"speed": speed, "steering": steer if abs(speed) >= MIN_STEERING_SPEED else 0.0, "acceleration": acc}


class RecordedVehicle(_FrameStats, Vehicle):
    """The policy-driven ego (``ContinuousAction``), recording what it applied per frame."""

    command = STRAIGHT
    refused = False  # a policy is never refused: it does what its actions say

    def issue(self, command: int | str) -> bool:
        self.command = command_index(command)
        return True

    def manoeuvre(self) -> int:
        return self.command


class ExpertVehicle(_FrameStats, IDMVehicle):
    """IDM ego whose lane changes and routes follow commands (see the module docstring).

    Args (beyond ``IDMVehicle``'s): kind: "highway", "intersection" or "roundabout".
    """

    kind = "highway"

    def __init__(self, *args, kind: str = "highway", **kwargs) -> None:
        super().__init__(*args, enable_lane_change=False, **kwargs)  # no spontaneous MOBIL changes
        self.kind = kind
        self.command = STRAIGHT
        self.route_command = STRAIGHT
        self.refused = False

    def act(self, action=None) -> None:
        """Ignores the env's action: the expert drives itself. Its steering and routes are highway-env's; its IDM
        acceleration measures each lane's gap along that lane (:meth:`_idm_acceleration`)."""
        super().act()
        if not self.crashed:
            self.action["acceleration"] = self._idm_acceleration()

    def _idm_acceleration(self) -> float:
        """IDM on the ego's lane and, while its target lane differs, the lower of that and IDM on the target lane.

        highway-env's ``IDMVehicle.act`` measures the target lane's gap along the ego's own lane. Where the target is
        a lane that starts elsewhere (a roundabout's exit road, while the ego is still on the ring) that puts a car
        far down the exit road beside the ego: it braked at -6 m/s^2 with no car near (seed 118 of the roundabout).
        """
        acceleration = self._lane_acceleration(self.lane_index)
        if self.lane_index != self.target_lane_index:
            acceleration = min(acceleration, self._lane_acceleration(self.target_lane_index))
        return float(np.clip(acceleration, -self.ACC_MAX, self.ACC_MAX))

    def _lane_acceleration(self, lane_index) -> float:
        """IDM's acceleration behind the car ahead on ``lane_index``, its gap measured along that lane."""
        front, _ = self.road.neighbour_vehicles(self, lane_index)
        acceleration = self.acceleration(self)  # IDM's free-road term: toward the target speed
        if front is not None:
            gap = self.lane_distance_to(front, self.road.network.get_lane(lane_index))
            acceleration -= self.COMFORT_ACC_MAX * (self.desired_gap(self, front) / utils.not_zero(gap)) ** 2
        return acceleration

    def step(self, dt: float) -> None:
        """One simulation tick that never drives backwards: braking stops at 0 m/s. IDM has no floor and
        highway-env's kinematics go down to -40 m/s, so a hard brake near standstill reversed the ego (to -22 m/s
        over 5 s at a roundabout's exit, seed 118)."""
        if self.action and not self.crashed:
            self.action["acceleration"] = max(self.action["acceleration"], -max(float(self.speed), 0.0) / dt)
        super().step(dt)

    def issue(self, command: int | str) -> bool:
        """Issue a command; returns False (and records a refusal) where it is impossible."""
        c = command_index(command)
        self.command = c
        ok = self._issue_lane_change(c) if self.kind == "highway" else self._issue_route(c)
        self.refused = not ok
        return ok

    def _issue_lane_change(self, c: int) -> bool:
        if c == STRAIGHT:
            return True
        if c == U_TURN or self.lane_index != self.target_lane_index:  # no u-turns; one change at a time
            return False
        _from, _to, _id = self.lane_index
        new_id = _id - 1 if c == LEFT else _id + 1
        if not 0 <= new_id < len(self.road.network.graph[_from][_to]):
            return False
        target = (_from, _to, new_id)
        if not self.road.network.get_lane(target).is_reachable_from(self.position) or not self._safe(target):
            return False
        self.target_lane_index = target
        return True

    def _safe(self, lane_index) -> bool:
        """MOBIL's safety criterion: the new follower must not brake harder than the limit."""
        preceding, following = self.road.neighbour_vehicles(self, lane_index)
        imposed = self.acceleration(ego_vehicle=following, front_vehicle=self)
        # IDM then closes in behind the new leader; only a gap shorter than a car is refused.
        gap_ok = preceding is None or self.lane_distance_to(preceding) > 2 * self.LENGTH
        return imposed >= -self.LANE_CHANGE_MAX_BRAKING_IMPOSED and gap_ok

    def _issue_route(self, c: int) -> bool:
        routes = INTERSECTION_ROUTES if self.kind == "intersection" else ROUNDABOUT_ROUTES
        approach = ("o0", "ir0") if self.kind == "intersection" else ("ser", "ses")
        if c not in routes or self.lane_index[:2] != approach:
            return False  # no such route, or the junction is already entered
        self.plan_route_to(routes[c])
        self.route_command = c
        return True

    def take_route(self, c: int) -> None:
        """Drive the route of command ``c`` from wherever the ego is now (a hand-over mid-episode, see
        :meth:`pfp_rl.envs.scenarios.DrivingSession.hand_over`); off the route's network it follows its lane."""
        routes = INTERSECTION_ROUTES if self.kind == "intersection" else ROUNDABOUT_ROUTES
        self.command = self.route_command = c
        if c in routes:
            self.plan_route_to(routes[c])

    def manoeuvre(self) -> int:
        """The manoeuvre being executed now (same indices as the commands)."""
        if self.kind != "highway":
            return self.route_command
        if self.target_lane_index[:2] == self.lane_index[:2] and self.target_lane_index[2] != self.lane_index[2]:
            return LEFT if self.target_lane_index[2] < self.lane_index[2] else RIGHT
        return STRAIGHT


def install_ego(env, *, kind: str, expert: bool, target_speed: float | None = None):
    """Replace ``env.vehicle`` (after ``reset``) by an :class:`ExpertVehicle` or :class:`RecordedVehicle`.

    ``env`` is the unwrapped highway-env env. The new ego takes the old one's place in
    ``road.vehicles`` and ``controlled_vehicles``, at the same position, heading and speed.
    """
    old = env.vehicle
    if expert:
        lane = old.lane_index
        new = ExpertVehicle(
            env.road, old.position, heading=old.heading, speed=old.speed, target_lane_index=lane,
            target_speed=target_speed or max(old.speed, 1.0), kind=kind,
        )
        if kind != "highway":
            new.issue(STRAIGHT)
    else:
        new = RecordedVehicle(env.road, old.position, heading=old.heading, speed=old.speed)
    new._reset_stats()
    env.road.vehicles[env.road.vehicles.index(old)] = new
    env.controlled_vehicles[0] = new
    return new


def normalised_action(acceleration: float, steering: float, *,
                      acceleration_range: tuple[float, float] = ACCELERATION_RANGE,
                      steering_range: tuple[float, float] = STEERING_RANGE) -> np.ndarray:
    """Applied controls -> the [-1, 1] action ``ContinuousAction`` expects (the inverse of its linear
    map of [-1, 1] onto each range). Shape: [2] float32.

    The expert can exceed ContinuousAction's ranges (IDM brakes to 6 m/s^2, steering to pi/3):
    those values are clipped, since a policy could not send them anyway.
    """
    def inverse(value: float, bounds: tuple[float, float]) -> float:
        lo, hi = bounds
        return 2 * (value - lo) / (hi - lo) - 1

    a = np.clip([inverse(acceleration, acceleration_range), inverse(steering, steering_range)], -1.0, 1.0)
    return a.astype(np.float32)
