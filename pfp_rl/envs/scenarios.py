"""highway-env scenarios and one driving session: gym env + expert or recorded ego + rasteriser.

:class:`DrivingSession` is the numpy core shared by the torchrl env (:mod:`pfp_rl.envs.highway`)
and the data collection (:mod:`pfp_rl.data.dataset`): reset and step give per-frame records of pixels,
labels and controls. No torch here.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np

from pfp_rl.envs.bev import BEVFrame, BEVRasteriser, BEVSpec, flow_to_next
from pfp_rl.envs.expert import (
    COMMANDS,
    LEFT,
    RIGHT,
    STRAIGHT,
    command_index,
    install_ego,
    normalised_action,
)


def _with_continuous_rewards(base):
    """highway-env's roundabout and merge rewards assume discrete actions (``action in [0, 2]``),
    which fails for ContinuousAction's arrays; this subclass scores lane changes as 0 instead."""

    class ContinuousActionEnv(base):
        def _rewards(self, action) -> dict[str, float]:
            return super()._rewards(action if np.ndim(action) == 0 else -1)

    ContinuousActionEnv.__name__ = f"Continuous{base.__name__}"
    return ContinuousActionEnv


def _register_continuous_envs() -> None:
    from highway_env.envs.merge_env import ConnectedLaneMergeEnv
    from highway_env.envs.roundabout_env import ConnectedLaneRoundaboutEnv

    for env_id, base in (("pfp_rl/roundabout-v1", ConnectedLaneRoundaboutEnv), ("pfp_rl/merge-v1", ConnectedLaneMergeEnv)):
        if env_id not in gym.registry:
            gym.register(env_id, entry_point=_with_continuous_rewards(base))


@dataclass(frozen=True)
class Scenario:
    """A highway-env env id with our overrides.

    ``kind`` picks the command semantics (lane changes or routes); ``commands`` are those the
    random navigator issues; ``metres_per_pixel`` is the default scale (about 1 s of travel
    ahead in a 64-pixel view).
    """

    env_id: str
    kind: str
    metres_per_pixel: float
    commands: tuple[int, ...]
    config: dict = field(default_factory=dict)


SCENARIOS: dict[str, Scenario] = {
    "highway": Scenario("highway-fast-v0", "highway", 1.0, (STRAIGHT, LEFT, RIGHT), {"duration": 20}),
    "merge": Scenario("pfp_rl/merge-v1", "highway", 1.0, (STRAIGHT, LEFT, RIGHT)),
    "racetrack": Scenario("racetrack-v1", "highway", 0.5, (STRAIGHT, LEFT, RIGHT), {"duration": 20}),
    "intersection": Scenario("intersection-v2", "intersection", 0.75, (STRAIGHT, LEFT, RIGHT)),
    "roundabout": Scenario("pfp_rl/roundabout-v1", "roundabout", 0.75, (0, 1, 2, 3)),
}
MAX_EPISODE_SECONDS = 60.0
"""Time limit of scenarios that have none of their own (merge ends when the ego passes the ramp)."""
# How often (per frame) the highway navigator asks for a lane change: ~ every 2 s at 5 Hz.
LANE_CHANGE_PROBABILITY = 0.1


def get_scenario(name: str) -> Scenario:
    if name not in SCENARIOS:
        raise ValueError(f"Unknown scenario {name!r}; expected one of {tuple(SCENARIOS)}.")
    return SCENARIOS[name]


def make_gym_env(scenario: str, *, frame_rate: int = 5, simulation_frequency: int | None = None,
                 duration: float | None = None) -> gym.Env:
    """The highway-env env of ``scenario`` with ContinuousAction and ``frame_rate`` policy steps/s."""
    import highway_env  # noqa: F401  (registers the env ids, also inside worker processes)

    _register_continuous_envs()

    spec = get_scenario(scenario)
    entry = gym.spec(spec.env_id).entry_point
    env_class = gym.envs.registration.load_env_creator(entry) if isinstance(entry, str) else entry
    default_sim = env_class.default_config()["simulation_frequency"]
    sim = simulation_frequency or max(default_sim, frame_rate)
    if not (isinstance(frame_rate, (int, np.integer)) and frame_rate >= 1 and sim % frame_rate == 0):
        divisors = tuple(d for d in range(1, sim + 1) if sim % d == 0)
        raise ValueError(
            f"frame_rate={frame_rate!r} does not divide the simulation frequency {sim} Hz of scenario "
            f"{scenario!r}; use one of {divisors} or pass simulation_frequency= a multiple of it."
        )
    config = {
        "action": {"type": "ContinuousAction"},
        "observation": {"type": "Kinematics"},
        "policy_frequency": int(frame_rate),
        "simulation_frequency": int(sim),
        **spec.config,
    }
    if duration is not None:
        config["duration"] = duration
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make(spec.env_id, config=config)
    _skip_observation(env.unwrapped)
    return env


def time_limit_frames(env: gym.Env, frame_rate: int) -> int:
    """An episode's time limit in frames: the env's ``duration`` (s), or :data:`MAX_EPISODE_SECONDS`."""
    return int(math.ceil((env.unwrapped.config.get("duration") or MAX_EPISODE_SECONDS) * frame_rate))


class _NoObservation:
    """Stands in for highway-env's observation: ours is the bird's-eye view, and its Kinematics
    observation (a pandas DataFrame per step) cost about a fifth of the step time."""

    def __init__(self, space):
        self._space = space

    def space(self):
        return self._space

    def observe(self):
        return np.zeros(self._space.shape, self._space.dtype)


def _skip_observation(u) -> None:
    define_spaces = u.define_spaces

    def define_spaces_without_observation():  # reset() calls define_spaces() again each episode
        define_spaces()
        u.observation_type = _NoObservation(u.observation_space)

    u.define_spaces = define_spaces_without_observation
    u.define_spaces()


class DrivingSession:
    """One scenario's gym env with our ego and rasteriser; numpy records per frame.

    Args:
        scenario: a key of ``SCENARIOS``.
        spec: bird's-eye view size and scale.
        frame_rate: frames (policy steps) per second.
        expert: the ego drives itself (the action passed to :meth:`step` is ignored).
        command: a fixed command for every episode (name or index), else a random navigator.
        noise_std: pixel noise of the input image.
    """

    def __init__(self, scenario: str, spec: BEVSpec, *, frame_rate: int = 5, expert: bool = True,
                 command: int | str | None = None, noise_std: float = 6.0,
                 simulation_frequency: int | None = None, duration: float | None = None) -> None:
        self.scenario = get_scenario(scenario)
        self.name = scenario
        self.spec = spec
        self.frame_rate = frame_rate
        self.expert = self.expert_by_default = expert
        self.fixed_command = None if command is None else command_index(command)
        self.noise_std = noise_std
        self.env = make_gym_env(scenario, frame_rate=frame_rate, simulation_frequency=simulation_frequency,
                                duration=duration)
        self.rng = np.random.default_rng(0)

    @property
    def action_ranges(self) -> dict[str, tuple[float, float]]:
        """``acceleration_range`` (m/s^2) and ``steering_range`` (rad) of the env's ContinuousAction."""
        action_type = self.env.unwrapped.action_type
        return {name: tuple(float(v) for v in getattr(action_type, name))
                for name in ("acceleration_range", "steering_range")}

    @property
    def speed_limit(self) -> float:
        """The fastest speed limit (m/s) of the road's lanes (highway-env's ``lane.speed_limit``)."""
        return max(float(lane.speed_limit) for lane in self.env.unwrapped.road.network.lanes_list())

    @property
    def frame_limit(self) -> int:
        """The episode's time limit in frames (:func:`time_limit_frames`)."""
        return time_limit_frames(self.env, self.frame_rate)

    @property
    def ego(self):
        return self.env.unwrapped.vehicle

    def nearest_vehicle(self) -> float:
        """Metres from the ego's centre to the nearest other vehicle's (inf when there is none)."""
        ego = self.ego
        others = [v for v in self.env.unwrapped.road.vehicles if v is not ego]
        return min((float(np.linalg.norm(np.asarray(v.position) - np.asarray(ego.position))) for v in others),
                   default=float("inf"))

    def reset(self, seed: int) -> dict:
        """Start an episode; the returned record is frame 0 (flow still unknown)."""
        self.env.reset(seed=int(seed))
        u = self.env.unwrapped
        self.rng = np.random.default_rng([int(seed), 1])
        self.expert = self.expert_by_default  # a hand-over lasts until the episode ends
        self.target_speed = max(float(u.vehicle.speed), 1.0)  # the expert's cruise speed, kept across hand-overs
        install_ego(u, kind=self.scenario.kind, expert=self.expert, target_speed=self.target_speed)
        self.bev = BEVRasteriser(u.road, self.spec, noise_std=self.noise_std, seed=int(seed))
        if self.scenario.kind != "highway":
            choice = self.fixed_command if self.fixed_command is not None else self.rng.choice(self.scenario.commands)
            self.ego.issue(int(choice))
        else:
            self.ego.issue(STRAIGHT)
        self._user_command = False
        self.frame = self.bev.render(self.ego, u.road)
        return self._record(self.frame)

    def issue(self, command: int | str) -> bool:
        """Issue a command now, overriding the navigator for the next frame (recorded in the next
        frame's record, with its refusal); False if refused."""
        self._user_command = True
        return self.ego.issue(command)

    def hand_over(self, expert: bool) -> None:
        """Give the wheel to the expert (True) or back to the policy (False) mid-episode.

        The new driver takes the ego's place at its position, heading and speed, with its command;
        the expert keeps the episode's cruise speed and drives the command's route from where the ego
        is (DAgger's expert take-overs, :mod:`pfp_rl.policies.dagger`). The rasteriser and the frame stats go on.
        """
        if bool(expert) == self.expert:
            return
        u = self.env.unwrapped
        command = int(getattr(self.ego, "command", STRAIGHT))
        install_ego(u, kind=self.scenario.kind, expert=bool(expert), target_speed=self.target_speed)
        self.expert = bool(expert)
        if expert and self.scenario.kind != "highway":
            self.ego.take_route(command)
        else:
            self.ego.issue(command)

    def step(self, action: np.ndarray | None) -> tuple[dict, dict, float, bool, bool]:
        """Advance one frame.

        Returns (past, record, reward, terminated, truncated): ``past`` holds what became known
        about the previous frame (its flow to this one, the controls applied over its ticks, the
        applied action); ``record`` is the new frame.
        """
        u = self.env.unwrapped
        a = np.zeros(2, np.float32) if action is None else np.asarray(action, np.float32)
        _, reward, terminated, truncated, _ = self.env.step(a)
        stats = self.ego.pop_frame_stats()
        new = self.bev.render(self.ego, u.road)
        flow, valid = flow_to_next(self.frame, new, self.spec)
        past = {
            "flow": flow, "flow_valid": valid,
            "speed": stats["speed"], "steering": stats["steering"], "acceleration": stats["acceleration"],
            "action": normalised_action(stats["acceleration"], stats["steering"], **self.action_ranges)
            if self.expert else np.clip(a, -1, 1),
        }
        self.frame = new
        if not (terminated or truncated or self._user_command):
            self._navigate()
        self._user_command = False
        record = self._record(new)
        if self.scenario.kind != "highway":
            self.ego.refused = False  # a route refusal is reported once; the old route goes on
        return past, record, float(reward), bool(terminated), bool(truncated)

    def _navigate(self) -> None:
        """The random navigator of highways: lane changes now and then, lane keeping otherwise."""
        ego = self.ego
        if self.scenario.kind != "highway":
            return
        if self.fixed_command is not None:
            ego.issue(self.fixed_command)
        elif ego.manoeuvre() == STRAIGHT or ego.refused:
            change = self.rng.uniform() < LANE_CHANGE_PROBABILITY
            ego.issue(int(self.rng.choice([LEFT, RIGHT])) if change else STRAIGHT)

    def _record(self, frame: BEVFrame) -> dict:
        ego = self.ego
        return {
            "pixels": frame.pixels, "segmentation": frame.segmentation,
            "depth": frame.depth, "depth_valid": frame.depth_valid,
            "speed": float(ego.speed), "steering": float(ego.action.get("steering", 0.0)) if ego.action else 0.0,
            "acceleration": float(ego.action.get("acceleration", 0.0)) if ego.action else 0.0,
            "command": int(getattr(ego, "command", STRAIGHT)), "manoeuvre": int(ego.manoeuvre()),
            "command_refused": bool(ego.refused),
        }


__all__ = ["COMMANDS", "MAX_EPISODE_SECONDS", "SCENARIOS", "Scenario", "DrivingSession", "get_scenario", "make_gym_env", "time_limit_frames"]
