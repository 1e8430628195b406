"""highway-env scenarios as a torchrl env whose observations carry bird's-eye pixels and labels.

Flow and applied controls need the *next* frame: the flow of frame t points into frame t+1, and
the expert's speed, steering and acceleration are averaged over the simulation ticks between the
two. torchrl's ``_step`` is out-of-place, so the step emits them in the next observation under
``"transition"`` (``("transition", "flow" | "flow_valid" | "action" | "speed" | "steering" |
"acceleration")``): in a rollout or ``Collector`` batch, row t's ``("next", "transition", ...)``
describes frame t -> t+1. :func:`frames_from_transitions` turns such a batch into the stored layout
(``("labels", "flow")`` etc. at the root of frame t, the applied action at ``"action"``).

Examples:
    >>> from pfp_rl.envs.highway import make_highway_env, frames_from_transitions
    >>> env = make_highway_env("intersection", image_size=(32, 32), expert=True, seed=0)
    >>> frames = frames_from_transitions(env.rollout(3, break_when_any_done=False))
    >>> frames["labels", "flow"].shape
    torch.Size([3, 2, 32, 32])
"""
from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, TransformedEnv

from pfp_rl import keys
from pfp_rl.envs.bev import CLASSES, BEVSpec
from pfp_rl.envs.expert import COMMANDS
from pfp_rl.envs.scenarios import SCENARIOS, DrivingSession, get_scenario

_TRANSITION_TO_FRAME = {
    "flow": keys.FLOW, "flow_valid": keys.FLOW_VALID, "action": keys.ACTION,
    "speed": keys.SPEED, "steering": keys.STEERING, "acceleration": keys.ACCELERATION,
}


def make_highway_env(
    scenario: str,
    *,
    image_size: tuple[int, int] = (64, 64),
    metres_per_pixel: float | None = None,
    frame_rate: int = 5,
    seed: int = 0,
    expert: bool = False,
    command: int | str | None = None,
    noise_std: float = 6.0,
    duration: float | None = None,
    simulation_frequency: int | None = None,
) -> HighwayBEVEnv:
    """A torchrl env of ``scenario`` (one of ``SCENARIOS``) with bird's-eye observations and labels.

    Args:
        scenario: "highway", "merge", "racetrack", "intersection" or "roundabout".
        image_size: (H, W) of the view.
        metres_per_pixel: view scale; default per scenario (1.0 highways, 0.75 junctions).
        frame_rate: frames per second (default 5, the paper's); must divide the simulation frequency.
        seed: first episode's seed; episode k after it uses ``seed + k``.
        expert: the ego drives itself with :class:`~pfp_rl.envs.expert.ExpertVehicle`, ignores the
            action and writes the applied, normalised action to ``"action"``.
        command: fixed command for every episode; default a random navigator.
        duration: episode time limit in seconds (default: the scenario's).
    """
    spec = BEVSpec(tuple(image_size), metres_per_pixel or get_scenario(scenario).metres_per_pixel)
    session = DrivingSession(scenario, spec, frame_rate=frame_rate, expert=expert, command=command,
                             noise_std=noise_std, duration=duration, simulation_frequency=simulation_frequency)
    return HighwayBEVEnv(session, seed=seed)


class HighwayBEVEnv(EnvBase):
    """torchrl wrapper of a :class:`~pfp_rl.envs.scenarios.DrivingSession`; batch size ``[]``.

    Observation (per step): ``"pixels"`` uint8 [3, H, W]; ``("labels", "segmentation")`` int64
    [H, W]; ``("labels", "depth")`` float32 [1, H, W] and ``"depth_valid"`` bool [1, H, W];
    ``"speed"`` (instantaneous), ``"steering"``, ``"acceleration"`` (last tick) float32 [1];
    ``"command"``, ``"manoeuvre"`` int64 []; ``"command_refused"`` bool []; and
    ``("transition", ...)``: the previous frame's ``"flow"`` float32 [2, H, W] / ``"flow_valid"``
    bool [1, H, W] into this one, and the ``"action"`` [2], ``"speed"``, ``"steering"``,
    ``"acceleration"`` [1] applied (tick averages) in between (zeros / invalid after reset). Action: ``"action"`` float32 [2] in [-1, 1]
    (ContinuousAction: acceleration, steering). Reward: highway-env's, float32 [1].
    """

    batch_locked = True

    def __init__(self, session: DrivingSession, *, seed: int = 0) -> None:
        super().__init__(device="cpu", batch_size=torch.Size([]))
        self.session = session
        self._next_seed = int(seed)
        h, w = session.spec.image_size
        f32 = torch.float32
        self.observation_spec = Composite(
            pixels=Bounded(0, 255, (3, h, w), dtype=torch.uint8),
            labels=Composite(
                segmentation=Bounded(0, len(CLASSES) - 1, (h, w), dtype=torch.int64),
                depth=Unbounded((1, h, w), dtype=f32),
                depth_valid=Unbounded((1, h, w), dtype=torch.bool),
            ),
            transition=Composite(
                flow=Unbounded((2, h, w), dtype=f32),
                flow_valid=Unbounded((1, h, w), dtype=torch.bool),
                action=Bounded(-1.0, 1.0, (2,), dtype=f32),
                speed=Unbounded((1,), dtype=f32),
                steering=Unbounded((1,), dtype=f32),
                acceleration=Unbounded((1,), dtype=f32),
            ),
            speed=Unbounded((1,), dtype=f32),
            steering=Unbounded((1,), dtype=f32),
            acceleration=Unbounded((1,), dtype=f32),
            command=Bounded(0, len(COMMANDS) - 1, (), dtype=torch.int64),
            manoeuvre=Bounded(0, len(COMMANDS) - 1, (), dtype=torch.int64),
            command_refused=Unbounded((), dtype=torch.bool),
        )
        self.action_spec = Bounded(-1.0, 1.0, (2,), dtype=f32)
        self.reward_spec = Unbounded((1,), dtype=f32)
        self.done_spec = Composite(
            done=Categorical(2, (1,), dtype=torch.bool),
            terminated=Categorical(2, (1,), dtype=torch.bool),
            truncated=Categorical(2, (1,), dtype=torch.bool),
        )

    @property
    def scenario(self) -> str:
        return self.session.name

    def issue_command(self, command: int | str) -> bool:
        """Issue a high-level command to the ego now; False where it is impossible (recorded)."""
        return self.session.issue(command)

    def _obs(self, record: dict, past: dict | None = None) -> TensorDict:
        h, w = self.session.spec.image_size
        t = torch.as_tensor
        f32 = torch.float32
        if past is None:  # at reset nothing has happened yet: zero controls, flow all invalid
            past = {"flow": np.zeros((2, h, w), np.float32), "flow_valid": np.zeros((1, h, w), bool),
                    "action": np.zeros(2, np.float32), "speed": 0.0, "steering": 0.0, "acceleration": 0.0}
        return TensorDict(
            {
                keys.PIXELS: t(record["pixels"]),
                keys.LABELS: {
                    "segmentation": t(record["segmentation"]),
                    "depth": t(record["depth"]),
                    "depth_valid": t(record["depth_valid"]),
                },
                keys.TRANSITION: {
                    "flow": t(past["flow"]),
                    "flow_valid": t(past["flow_valid"]),
                    "action": t(past["action"], dtype=f32),
                    "speed": torch.tensor([past["speed"]], dtype=f32),
                    "steering": torch.tensor([past["steering"]], dtype=f32),
                    "acceleration": torch.tensor([past["acceleration"]], dtype=f32),
                },
                keys.SPEED: torch.tensor([record["speed"]], dtype=f32),
                keys.STEERING: torch.tensor([record["steering"]], dtype=f32),
                keys.ACCELERATION: torch.tensor([record["acceleration"]], dtype=f32),
                keys.COMMAND: torch.tensor(record["command"], dtype=torch.int64),
                keys.MANOEUVRE: torch.tensor(record["manoeuvre"], dtype=torch.int64),
                keys.COMMAND_REFUSED: torch.tensor(record["command_refused"]),
            },
            batch_size=[],
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDict:
        record = self.session.reset(self._next_seed)
        self._next_seed += 1
        out = self._obs(record)
        for key in (keys.DONE, keys.TERMINATED, keys.TRUNCATED):
            out.set(key, torch.zeros(1, dtype=torch.bool))
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDict:
        action = None if self.session.expert else tensordict.get(keys.ACTION).detach().cpu().numpy()
        past, record, reward, terminated, truncated = self.session.step(action)
        out = self._obs(record, past)
        out.set(keys.REWARD, torch.tensor([reward], dtype=torch.float32))
        out.set(keys.DONE, torch.tensor([terminated or truncated]))
        out.set(keys.TERMINATED, torch.tensor([terminated]))
        out.set(keys.TRUNCATED, torch.tensor([truncated]))
        return out

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self._next_seed = int(seed)


def driving_session(env: EnvBase) -> DrivingSession | None:
    """The :class:`~pfp_rl.envs.scenarios.DrivingSession` behind ``env`` (a :func:`make_highway_env` env, bare
    or in a ``TransformedEnv``), or None for any other env."""
    base = env.base_env if isinstance(env, TransformedEnv) else env
    return getattr(base, "session", None)


def frames_from_transitions(batch: TensorDictBase) -> TensorDict:
    """A rollout / Collector batch [..., T] of this env -> the stored frame layout [..., T].

    Row t keeps frame t's observation and labels, gains ``("labels", "flow")``,
    ``("labels", "flow_valid")`` (t -> t+1; sampled windows move it to frame t+1,
    :func:`pfp_rl.data.sampling.flows_into_frames`), the applied ``"action"``, ``"speed"``, ``"steering"`` and
    ``"acceleration"`` from ``("next", "transition", ...)``, and keeps ``("next", "done" |
    "terminated" | "truncated" | "reward")``. Next observations are dropped (frame t+1 is row t+1).
    """
    out = batch.exclude(keys.NEXT, keys.TRANSITION, "collector")
    for name, key in _TRANSITION_TO_FRAME.items():
        out.set(key, batch.get((keys.NEXT, keys.TRANSITION, name)))
    for key in (keys.DONE, keys.TERMINATED, keys.TRUNCATED, keys.REWARD):
        out.set((keys.NEXT, key), batch.get((keys.NEXT, key)))
    return out


__all__ = ["driving_session", "frames_from_transitions", "HighwayBEVEnv", "SCENARIOS", "make_highway_env"]
