"""DAgger for the imitation policy: the policy drives, the expert takes over now and then, and what
the expert does from the policy's states becomes training data.

Behaviour cloning learns from the expert's own states; in closed loop the policy's small errors take
it where the expert never went, and there it has learnt nothing (Ross et al., *A Reduction of
Imitation Learning to No-Regret Online Learning*, 2011). highway-env's expert can drive from any
state, so it can label the policy's. Each episode alternates:

1. the policy (:class:`~pfp_rl.policies.ImitationPolicy` of a checkpoint) drives for a random
   ``policy_frames`` frames, and its errors accumulate (with ``takeover_radius``, only until another
   vehicle comes that close);
2. the expert takes over where the ego is (:meth:`~pfp_rl.envs.scenarios.DrivingSession.hand_over`)
   for ``expert_frames`` frames, with the episode's command and route;

and so on until the episode ends. Each take-over is stored as one episode of the dataset: the last
T - 1 frames the policy drove (the context), then the expert's frames. Every window's present frame
is therefore one the expert drove from (the first one the state the policy reached) and its control
targets, the speed and steering of the next N_c frames, are the expert's: its labels of the states
the policy visits. The frames have the layout of expert data (:mod:`pfp_rl.data.dataset`), so training
mixes them with the expert's datasets as they are (``pfp-rl imitate --data EXPERT DAGGER``).

Examples:
    >>> from pfp_rl.data.dataset import collect_expert_data   # doctest: +SKIP
    >>> collect_expert_data("data/dagger1", "intersection", 10, seed=60000,
    ...                     dagger=DaggerSettings("pfp_rl/assets/cpu_policy.pt"))   # doctest: +SKIP
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp

from pfp_rl import keys
from pfp_rl.config.parts import DataConfig
from pfp_rl.envs.highway import frames_from_transitions, make_highway_env
from pfp_rl.envs.scenarios import get_scenario
from pfp_rl.policies.history import with_init_tracker
from pfp_rl.policies.imitation_policy import ImitationPolicy
from pfp_rl.training.checkpoint import checkpoint_config, load_checkpoint, load_model


@dataclass(frozen=True)
class DaggerSettings:
    """Who drives when, in a DAgger episode (see the module docstring).

    Args:
        checkpoint: the model whose :class:`~pfp_rl.policies.ImitationPolicy` drives.
        policy_frames: (lo, hi): the policy drives a uniform number of frames in [lo, hi] before each
            take-over.
        expert_frames: frames the expert drives per take-over; at least N_c (one control target).
        takeover_radius: metres; when set, the expert also takes over as soon as another vehicle comes this
            close to the policy-driven ego, so its labels cover the states where the policy has to yield.
    """

    checkpoint: str
    policy_frames: tuple[int, int] = (3, 15)
    expert_frames: int = 10
    takeover_radius: float | None = None

    def __post_init__(self) -> None:
        lo, hi = self.policy_frames
        if not (isinstance(lo, int) and isinstance(hi, int) and 1 <= lo <= hi):
            raise ValueError(f"policy_frames must be (lo, hi) with 1 <= lo <= hi, got {self.policy_frames!r}.")
        if not isinstance(self.expert_frames, int) or self.expert_frames < 1:
            raise ValueError(f"expert_frames must be a positive int, got {self.expert_frames!r}.")
        if self.takeover_radius is not None and not self.takeover_radius > 0:
            raise ValueError(f"takeover_radius must be > 0 metres (or None), got {self.takeover_radius!r}.")

    def check(self, image_size: tuple[int, int], frame_rate: int, data: DataConfig | None = None) -> int:
        """Check the policy sees ``image_size`` pixels at ``frame_rate``; returns its past frames T. ``data``
        is its model's ``config.data``, read from the checkpoint if not given."""
        if data is None:
            data = checkpoint_config(load_checkpoint(self.checkpoint), source=str(self.checkpoint)).data
        if data.frame_rate != frame_rate:
            raise ValueError(f"The DAgger policy {self.checkpoint} steps at {data.frame_rate} Hz; collect with "
                             f"--frame-rate {data.frame_rate}, not {frame_rate}.")
        if tuple(data.image_size) != tuple(image_size):
            h, w = data.image_size
            raise ValueError(f"The DAgger policy {self.checkpoint} sees {h}x{w} pixels; collect at that "
                             f"resolution (--resolution {h}x{w}), not {image_size[0]}x{image_size[1]}.")
        return data.past_frames

    def manifest(self) -> dict:
        """What a dataset's manifest records of these settings."""
        recorded = {"checkpoint": str(self.checkpoint), "policy_frames": list(self.policy_frames),
                    "expert_frames": self.expert_frames}
        if self.takeover_radius is not None:  # absent otherwise: datasets collected before it still append
            recorded["takeover_radius"] = self.takeover_radius
        return recorded


def frames_bound(settings: DaggerSettings, limit: int, past_frames: int) -> int:
    """Most frames one episode of ``limit`` steps can store: its own plus a context per take-over."""
    takeovers = limit // (settings.policy_frames[0] + settings.expert_frames) + 1
    return limit + 1 + takeovers * (past_frames - 1)


def expert_runs(by_expert: torch.Tensor) -> list[tuple[int, int]]:
    """``[a, b)`` of each maximal run of True in a [S] bool tensor.

    Examples:
        >>> expert_runs(torch.tensor([False, True, True, False, True]))
        [(1, 3), (4, 5)]
    """
    flags = [False, *by_expert.tolist(), False]
    edges = [i for i in range(1, len(flags)) if flags[i] != flags[i - 1]]
    return [(edges[i] - 1, edges[i + 1] - 1) for i in range(0, len(edges), 2)]


def split_takeovers(frames: TensorDict, by_expert: torch.Tensor, *, past_frames: int,
                    min_frames: int) -> list[TensorDict]:
    """One stored episode per take-over: ``past_frames - 1`` context frames, then the expert's run.

    Episodes shorter than ``min_frames`` (no full window) are dropped. Each ends with ``("next",
    "done")`` True, marked truncated unless the env ended it there.

    Shapes:
        frames [S] (the stored layout), by_expert [S] bool -> list of [S_k]
    """
    out = []
    for a, b in expert_runs(by_expert):
        start = max(a - (past_frames - 1), 0)
        if b - start < min_frames:
            continue
        chunk = frames[start:b].clone()
        done = chunk.get((keys.NEXT, keys.DONE))
        if not bool(done[-1]):
            chunk.get((keys.NEXT, keys.TRUNCATED))[-1] = True
            done[-1] = True
        out.append(chunk)
    return out


def collect_dagger_episode(scenario: str, seed: int, *, settings: DaggerSettings, image_size: tuple[int, int],
                           metres_per_pixel: float | None = None, frame_rate: int = 5,
                           duration: float | None = None) -> list[TensorDict]:
    """One DAgger episode: the policy drives, the expert takes over, each take-over a stored episode.

    On highway scenarios the policy-driven ego keeps its lane (command "straight", as in ``drive``).
    Returns the take-over episodes in the stored layout, without ``"episode"`` (see :func:`split_takeovers`).
    """
    torch.set_num_threads(1)  # workers run side by side
    model = load_model(settings.checkpoint)
    data = model.io.data
    settings.check(image_size, frame_rate, data)
    command = "straight" if get_scenario(scenario).kind == "highway" else None
    env = with_init_tracker(make_highway_env(scenario, image_size=image_size, metres_per_pixel=metres_per_pixel,
                                             frame_rate=frame_rate, seed=seed, expert=False, command=command,
                                             duration=duration))
    session = env.base_env.session
    policy = ImitationPolicy.for_env(model, env)
    rng = np.random.default_rng([int(seed), 2])
    lo, hi = settings.policy_frames
    td, rows, by_expert = env.reset(), [], []
    policy.reset()
    countdown = int(rng.integers(lo, hi + 1))
    for _ in range(session.frame_limit):
        td = policy(td)  # every frame, so its frame history is current when it drives again
        by_expert.append(session.expert)  # the expert ignores the action
        td = env.step(td)
        rows.append(td)
        if bool(td.get((keys.NEXT, keys.DONE))):
            break
        td = step_mdp(td)
        countdown -= 1
        near = (settings.takeover_radius is not None and not session.expert
                and session.nearest_vehicle() < settings.takeover_radius)
        if countdown == 0 or near:
            session.hand_over(not session.expert)
            countdown = settings.expert_frames if session.expert else int(rng.integers(lo, hi + 1))
    env.close()
    frames = frames_from_transitions(torch.stack(rows)).exclude(keys.IS_INIT, keys.CONTROL)
    return split_takeovers(frames, torch.tensor(by_expert), past_frames=data.past_frames,
                           min_frames=data.past_frames + data.control_horizon - 1)


__all__ = ["DaggerSettings", "collect_dagger_episode", "expert_runs", "frames_bound", "split_takeovers"]
