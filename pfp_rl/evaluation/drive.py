"""Closed-loop driving in highway-env: the expert, the imitation policy or the planner, with metrics.

Per episode (:class:`EpisodeResult`):

* ``collision``: the ego crashed (highway-env's ``vehicle.crashed``) at any step;
* ``mean_speed`` (m/s) and ``distance`` (m): the speed applied over each frame's ticks, summed / frame rate;
* ``on_road``: fraction of steps with the ego on a lane (lane keeping);
* ``completion``: fraction of the episode's time limit driven without a crash or leaving the road;
  1.0 when it reaches the time limit or, at intersections, arrives at its exit (route completion);
* ``decision_ms``: mean wall time of one policy call (0 for the expert, which acts inside the simulator).

On highway scenarios a policy-driven ego gets the fixed command "straight" unless ``command`` is given.

Videos (GIF) show the ego's view and, with a model, the imagined segmentation 1, N_f / 2 and N_f
steps ahead, imagined from each step's context with the actions then actually taken; each frame is
titled and carries the step, the time, and the speed, on-road and collision of that step.

Examples:
    >>> results = drive("expert", scenario="highway", episodes=1, max_steps=5)  # doctest: +SKIP
    >>> print(format_table(results))  # doctest: +SKIP
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import InteractionType, TensorDictModuleBase, set_interaction_type
from torchrl.envs.utils import step_mdp

from pfp_rl import keys
from pfp_rl.envs.highway import make_highway_env
from pfp_rl.envs.scene_reward import SceneReward
from pfp_rl.envs.world_model import PFPWorldModelEnv
from pfp_rl.evaluation import video
from pfp_rl.evaluation.markdown import markdown_table
from pfp_rl.evaluation.palette import PALETTE, colour_classes
from pfp_rl.models.pfp_model import PFPModel
from pfp_rl.policies.history import with_init_tracker
from pfp_rl.policies.imitation_policy import ImitationPolicy
from pfp_rl.policies.planning_policy import PlanningPolicy
from pfp_rl.training.checkpoint import load_model

POLICIES: tuple[str, ...] = ("expert", "imitation", "plan")
PolicyName = Literal["expert", "imitation", "plan"]

@dataclass
class EpisodeResult:
    """Metrics of one closed-loop episode (see the module docstring)."""

    policy: str
    scenario: str
    episode: int
    steps: int
    collision: bool
    mean_speed: float
    distance: float
    on_road: float
    completion: float
    decision_ms: float
    reward: float


class _ExpertAction(TensorDictModuleBase):
    """Placeholder action for the expert env, whose ego ignores it and drives itself."""

    in_keys: list = []
    out_keys = [keys.ACTION]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.set(keys.ACTION, torch.zeros(*tensordict.batch_size, 2))


def make_policy(name: PolicyName, model: PFPModel | None, env, *, planner: str = "cem",
                reward: SceneReward | None = None, prior: str | Path | PFPModel | None = None,
                **planner_kwargs) -> TensorDictModuleBase:
    """The policy ``name`` for ``env`` (a highway env made with ``expert=(name == "expert")``); a plan's
    ``prior`` (a checkpoint or model) makes it plan residuals on that model's imitation policy."""
    if name not in POLICIES:
        raise ValueError(f"Unknown policy {name!r}; expected one of {POLICIES}.")
    if name == "expert":
        return _ExpertAction()
    if model is None:
        raise ValueError(f"The {name!r} policy needs a trained model: pass --checkpoint CKPT.")
    if name == "imitation":
        return ImitationPolicy.for_env(model, env)
    if reward is not None:
        planner_kwargs["reward"] = reward
    if prior is not None:
        prior_model = prior if isinstance(prior, PFPModel) else load_model(prior)
        seen, expected = tuple(prior_model.io.data.image_size), tuple(model.io.data.image_size)
        if seen != expected or prior_model.io.data.frame_rate != model.io.data.frame_rate:
            raise ValueError(f"The planner's prior sees {seen} px at {prior_model.io.data.frame_rate} Hz, its world model "
                             f"{expected} px at {model.io.data.frame_rate} Hz: both read the same env, so pass a prior "
                             "trained at the world model's image size and frame rate (or --prior none).")
        planner_kwargs["prior"] = ImitationPolicy.for_env(prior_model, env)
    return PlanningPolicy.for_env(model, env, planner=planner, **planner_kwargs)  # type: ignore[arg-type]


def drive(policy: PolicyName, *, checkpoint: str | Path | None = None, model: PFPModel | None = None,
          scenario: str = "highway", episodes: int = 1, seed: int = 0, max_steps: int | None = None,
          command: str | None = None, planner: str = "cem", image_size: tuple[int, int] = (64, 64),
          metres_per_pixel: float | None = None, video_dir: str | Path | None = None, video_episodes: int = 1,
          prior: str | Path | PFPModel | None = None, **planner_kwargs) -> list[EpisodeResult]:
    """Run ``episodes`` closed-loop episodes of ``policy`` and return their metrics.

    Args:
        policy: "expert" (highway-env IDM/MOBIL expert), "imitation" (:class:`ImitationPolicy`) or
            "plan" (:class:`PlanningPolicy` with ``planner`` "cem" or "mppi" and ``planner_kwargs``).
        checkpoint / model: the trained model (a checkpoint path or the model itself); optional for
            the expert, where it only draws the imagined futures of the video.
        scenario, seed, command: the highway env's (``make_highway_env``); episode k uses seed + k, for the env and
            for torch's generator (a planner's random candidates), so an episode drives the same alone or in a run.
        max_steps: cap on steps per episode (default: the scenario's time limit).
        image_size: view size when there is no model (else the model's).
        metres_per_pixel: view scale (default: the scenario's, as `pfp-rl collect` records expert data;
            the control head of a policy learns from each scenario at the scale of its data).
        video_dir: write ``{policy}_{scenario}_ep{k}.gif`` for the first ``video_episodes`` episodes.
        prior: with "plan", the imitation policy (a checkpoint or model) whose action the planner corrects
            (:class:`PlanningPolicy`'s ``prior``); None: the planner searches absolute actions.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}.")
    if model is None and checkpoint is not None:
        model = load_model(checkpoint)
    frame_rate = 5
    if model is not None:  # the env runs at the model's image size and frame rate
        image_size, frame_rate = tuple(model.io.data.image_size), model.io.data.frame_rate
    if command is None and policy != "expert" and scenario in ("highway", "merge", "racetrack"):
        command = "straight"  # a policy-driven ego keeps its lane unless told otherwise
    env = with_init_tracker(make_highway_env(scenario, image_size=image_size, frame_rate=frame_rate, seed=seed,
                                             metres_per_pixel=metres_per_pixel, expert=policy == "expert",
                                             command=command))
    session = env.base_env.session
    reward = SceneReward.from_bev_spec(session.spec) if model is not None else None
    actor = make_policy(policy, model, env, planner=planner, reward=reward, prior=prior, **planner_kwargs)
    limit = session.frame_limit
    steps_cap = min(limit, max_steps) if max_steps else limit
    results = []
    for k in range(episodes):
        record = video_dir is not None and k < video_episodes
        with torch.random.fork_rng(devices=[]):  # a planner's random candidates: episode k's own, the caller's RNG kept
            torch.manual_seed(seed + k)
            result, frames = _episode(env, actor, policy=policy, episode=k, steps_cap=steps_cap, limit=limit,
                                      record=record)
        results.append(result)
        if record:
            _write_video(Path(video_dir) / f"{policy}_{scenario}_ep{k}.gif", frames, model=model,
                         reward=reward, frame_rate=session.frame_rate)
    env.close()
    return results


def _episode(env, actor, *, policy: str, episode: int, steps_cap: int, limit: int, record: bool):
    session = env.base_env.session
    td = env.reset()
    if hasattr(actor, "reset"):
        actor.reset()
    speeds, on_road, times, pixels, odometry, commands, actions, collided = [], [], [], [], [], [], [], []
    total_reward, collision, done, arrived = 0.0, False, False, False
    steps = 0
    while steps < steps_cap and not done:
        if record:
            pixels.append(td[keys.PIXELS].clone())
            odometry.append(torch.cat([td[keys.SPEED], td[keys.STEERING]]).float())
            commands.append(td[keys.COMMAND].reshape(()).clone())
        start = time.perf_counter()
        td = actor(td)
        times.append(time.perf_counter() - start)
        td = env.step(td)
        steps += 1
        ego = session.ego
        speeds.append(float(td[keys.SPEED]))  # filled in by the step: the speed applied over the frame
        actions.append(td[keys.ACTION].clone())
        on_road.append(bool(ego.on_road))
        collision |= bool(ego.crashed)
        collided.append(collision)
        total_reward += float(td[keys.NEXT, keys.REWARD])
        done = bool(td[keys.NEXT, keys.DONE])
        unwrapped = session.env.unwrapped
        arrived = bool(getattr(unwrapped, "has_arrived", lambda v: False)(ego))
        td = step_mdp(td)
    ok = not collision and all(on_road)
    reached = steps >= limit or arrived or (done and not collision and on_road[-1])
    driven = next((i for i, r in enumerate(on_road) if not r), steps)
    completion = 1.0 if ok and reached else min(driven, steps) / max(limit, 1)
    result = EpisodeResult(
        policy=policy, scenario=session.name, episode=episode, steps=steps, collision=collision,
        mean_speed=float(np.mean(speeds)) if speeds else 0.0,
        distance=float(np.sum(speeds) / session.frame_rate), on_road=float(np.mean(on_road)) if on_road else 1.0,
        completion=float(completion), decision_ms=1000 * float(np.mean(times)) if times else 0.0,
        reward=total_reward,
    )
    frames = ((torch.stack(pixels), torch.stack(odometry), torch.stack(commands), torch.stack(actions), speeds, on_road,
               collided)
              if record and pixels else None)
    return result, frames


@torch.no_grad()
def imagine_along(model: PFPModel, pixels: torch.Tensor, actions: torch.Tensor, *, steps: int | None = None,
                  reward: SceneReward | None = None, chunk: int = 32,
                  odometry: torch.Tensor | None = None, commands: torch.Tensor | None = None) -> torch.Tensor:
    """Imagined segmentation from every step of an episode, with the actions then taken.

    Step s's context is frames s-T+1..s (the first frame repeated before the start); its future
    uses actions s, s+1, ... (the last one repeated past the end). The latent is the present mean.
    A model with ``decoder.odometry`` also reads each frame's ``odometry``: (speed m/s, steering rad) as the
    env observed them at that frame, i.e. applied over the frame before it; the model reads frame i's as a
    dataset stores them, applied from i to i+1, so row i + 1 stands for frame i (the last row for itself).
    A model that forecasts the ego's controls (``decoder.odometry_controls="predicted"``) also reads each frame's
    high-level ``commands`` and moves the view along its own forecast, not along the actions.

    Shapes:
        pixels [S, 3, H, W] uint8, actions [S, 2], odometry [S, 2], commands [S] -> class indices [S, steps, H, W]
        (steps = N_f)
    """
    model = model.eval()
    data = model.io.data
    steps = steps or data.future_frames
    n = pixels.shape[0]
    if model.io.odometry and (odometry is None or tuple(odometry.shape) != (pixels.shape[0], 2)):
        raise ValueError(f"imagine_along with an odometry model (decoder.odometry=True) needs odometry [S, 2] = "
                         f"{(pixels.shape[0], 2)} (speed, steering per frame); got "
                         f"{None if odometry is None else tuple(odometry.shape)}.")
    if model.io.ego_forecast and (commands is None or tuple(commands.shape) != (pixels.shape[0],)):
        raise ValueError(f"imagine_along with a model that forecasts the ego's controls from its command "
                         f"(decoder.odometry_controls='predicted') needs commands [S] = {(pixels.shape[0],)} (one "
                         f"command index per frame); got {None if commands is None else tuple(commands.shape)}.")
    world = PFPWorldModelEnv(model, reward=reward, outputs=("segmentation",))
    frame_idx = (torch.arange(n)[:, None] + torch.arange(-data.past_frames + 1, 1)[None]).clamp_min(0)
    action_idx = (torch.arange(n)[:, None] + torch.arange(steps)[None]).clamp_max(n - 1)
    out = []
    for lo in range(0, n, chunk):
        sl = slice(lo, min(lo + chunk, n))
        context = TensorDict({keys.PIXELS: pixels[frame_idx[sl]]}, batch_size=[sl.stop - sl.start])
        if model.io.odometry:
            window = odometry[(frame_idx[sl] + 1).clamp_max(n - 1)]  # [chunk, T, 2], in the dataset's layout
            context.update({keys.SPEED: window[..., :1], keys.STEERING: window[..., 1:]})
        if commands is not None:
            context.set(keys.COMMAND, commands[sl].long())
        with set_interaction_type(InteractionType.DETERMINISTIC):
            state = world.reset(context)
        planned = actions[action_idx[sl]].to(torch.float32)
        rollout = world.rollout(steps, policy=_Replay(planned), tensordict=state, auto_reset=False,
                                break_when_any_done=False)
        out.append(rollout[keys.NEXT, keys.PRED_SEGMENTATION].argmax(-3))
    return torch.cat(out)


class _Replay:
    """Sets the precomputed action of each step: actions [*, steps, 2]."""

    def __init__(self, actions: torch.Tensor) -> None:
        self.actions, self.i = actions, 0

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(keys.ACTION, self.actions[..., self.i, :])
        self.i += 1
        return tensordict


def _video_views(pixels: torch.Tensor, odometry: torch.Tensor, commands: torch.Tensor, actions: torch.Tensor, *,
                 model: PFPModel | None, reward: SceneReward | None, frame_rate: int) -> list[tuple[str, np.ndarray]]:
    """The titled views of a video: the ego's and, with a model, the imagined segmentation 1, N_f / 2, N_f steps ahead.

    Shapes:
        pixels [S, 3, H, W] uint8, odometry [S, 2] (speed, steering), commands [S], actions [S, 2]
        -> [(title, [S, H, W, 3] uint8)]
    """
    views = [("ego view", pixels.permute(0, 2, 3, 1).numpy())]
    if model is not None:
        seg = imagine_along(model, pixels, actions, reward=reward, odometry=odometry, commands=commands)
        n_f, num_classes = seg.shape[1], model.io.data.num_classes
        for i in sorted({max(n_f // 2 - 1, 0), 0, n_f - 1}):
            views.append((f"imagined +{(i + 1) / frame_rate:.1f} s", colour_classes(seg[:, i], num_classes)))
    return views


def _write_video(path: Path, frames, *, model: PFPModel | None, reward: SceneReward | None, frame_rate: int) -> None:
    """A labelled GIF of one episode: titled panels, a status line per frame, the class legend below.

    Args:
        frames: ``_episode``'s recording, ``(pixels [S, 3, H, W] uint8, odometry [S, 2] (the observed speed
            and steering), commands [S], actions [S, 2], speeds [S] m/s,
            on_road [S] bool, collided [S] bool: a collision at or before the step)``; step s is the
            one taken from frame s, so its status is what that frame's decision led to.
    """
    if frames is None:
        return
    pixels, odometry, commands, actions, speeds, on_road, collided = frames
    views = _video_views(pixels, odometry, commands, actions, model=model, reward=reward, frame_rate=frame_rate)
    num_classes = model.io.data.num_classes if model is not None else len(PALETTE)
    n = len(pixels)
    status = [f"step {s + 1}/{n} · {s / frame_rate:.1f} s · speed {speeds[s]:.1f} m/s · "
              f"{'on road' if on_road[s] else 'OFF ROAD'} · {'COLLISION' if collided[s] else 'no collision'}"
              for s in range(n)]
    factor = video.panel_upscale(pixels.shape[-1])
    panels = [video.row([video.titled(video.upscale(v[s], factor), title) for title, v in views])
              for s in range(n)]
    width = max(panels[0].shape[1], max(video.text_width(line) for line in status))
    legend = [video.legend_strip(width, num_classes)] if model is not None else []
    alerts = [not road or crash for road, crash in zip(on_road, collided)]
    labelled = [video.column([video.text_line(line, width, colour=video.ALERT if alert else video.TEXT), panel,
                              *legend]) for line, panel, alert in zip(status, panels, alerts)]
    # 16 colours: the 10 label and text colours exact, 6 for the noisy ego view (20 s: 0.8 MB; 48 colours: 1.4 MB)
    video.write_gif(path, labelled, frame_ms=1000 / frame_rate, colours=16, num_classes=num_classes)


def summarize(results: list[EpisodeResult]) -> dict[str, float]:
    """Means over episodes; ``collision_rate`` is the fraction of episodes with a crash."""
    if not results:
        return {}
    return {
        "episodes": len(results),
        "collision_rate": float(np.mean([r.collision for r in results])),
        "mean_speed": float(np.mean([r.mean_speed for r in results])),
        "distance": float(np.mean([r.distance for r in results])),
        "on_road": float(np.mean([r.on_road for r in results])),
        "completion": float(np.mean([r.completion for r in results])),
        "decision_ms": float(np.mean([r.decision_ms for r in results])),
    }


def format_table(results: list[EpisodeResult]) -> str:
    """A Markdown table, one row per episode and a mean row."""
    header = ["policy", "scenario", "episode", "steps", "collision", "speed m/s", "distance m", "on road", "completion",
              "ms/decision"]
    rows = [[r.policy, r.scenario, r.episode, r.steps, int(r.collision), f"{r.mean_speed:.2f}", f"{r.distance:.1f}",
             f"{r.on_road:.2f}", f"{r.completion:.2f}", f"{r.decision_ms:.1f}"] for r in results]
    s = summarize(results)
    if s:
        rows.append(["**mean**", "", f"{s['episodes']} ep", "", f"{s['collision_rate']:.2f}", f"{s['mean_speed']:.2f}",
                     f"{s['distance']:.1f}", f"{s['on_road']:.2f}", f"{s['completion']:.2f}", f"{s['decision_ms']:.1f}"])
    return markdown_table(header, rows, align="l" * 10)


def write_results(results: list[EpisodeResult], path: str | Path) -> Path:
    """The Markdown table at ``path`` and the per-episode metrics and summary as JSON beside it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(format_table(results) + "\n")
    payload = {"episodes": [asdict(r) for r in results], "summary": summarize(results)}
    path.with_suffix(".json").write_text(json.dumps(payload, indent=2))
    return path


__all__ = ["POLICIES", "EpisodeResult", "drive", "format_table", "imagine_along", "make_policy", "summarize",
           "write_results"]
