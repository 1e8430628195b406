"""Benchmark 5: decision latency of ImitationPolicy and PlanningPolicy per control step vs real time.

The real-time budget of one control step is 1 / policy frequency of the highway env
(``make_highway_env(frame_rate=...)``, default 5 Hz: 200 ms). Timed interleaved in one process, on
one observation of the env (``"pixels"``, ``"command"``, ``"speed"``, ``"is_init"`` False, so the
frame history is full):

* ``imitation``: :class:`~pfp_rl.policies.ImitationPolicy` (perception, dynamics, control head);
* ``planning_cem``: :class:`~pfp_rl.policies.PlanningPolicy` with its defaults (torchrl's CEMPlanner
  over PFPWorldModelEnv: 6 candidates, top 2, 1 iteration, horizon 4, i.e. 24 imagined
  candidate-steps per decision, sized for real time on 1 CPU core), on an action-conditioned model of
  the same preset;
* ``planning_odometry``: the same defaults on the preset's own model, not action-conditioned, whose odometry
  the candidate actions drive (:meth:`PlanningPolicy.for_env`: ``kinematics``; only with ``decoder.odometry``,
  the ``cpu`` preset);
* ``planning_odometry_prior``: that planner correcting the ``imitation`` policy (``prior=``): the prior's
  decision, the search over residuals and the test of the best residual against the prior;
* ``planning_cem_large``: the same with a budget typical of torchrl's examples (:data:`LARGE_PLANNER`:
  64 candidates, top 8, 3 iterations, horizon 10 = 1920 candidate-steps), for scale;
* ``env_step``: one step of the real env (bird's-eye rendering and labels), for scale;
* with ``--shipped``, instead of the preset's fresh models: ``imitation_shipped`` and ``planning_shipped``, what
  ``pfp-rl drive --policy imitation`` and ``--policy plan`` run with their defaults on the shipped checkpoints
  (``cpu_policy.pt``, and ``cpu.pt`` correcting it), built by :func:`pfp_rl.evaluation.drive.make_policy`, on an
  env at their image size.

Reported: milliseconds per decision, the fraction of the budget used, decisions per second.

    python benchmarks/decision_latency.py
    python benchmarks/decision_latency.py --quick --preset debug
    python benchmarks/decision_latency.py --threads 1 --shipped --scenario intersection
"""
from __future__ import annotations

import inspect
import sys
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.common import base_parser, interleaved, parse, print_table, repeats_of, write_json  # noqa: E402
from pfp_rl import keys  # noqa: E402
from pfp_rl.config import PFPConfig  # noqa: E402
from pfp_rl.envs.highway import make_highway_env  # noqa: E402
from pfp_rl.envs.scene_reward import SceneReward  # noqa: E402
from pfp_rl.evaluation.drive import make_policy  # noqa: E402
from pfp_rl.models import build_model  # noqa: E402
from pfp_rl.policies import ImitationPolicy, PlanningPolicy, action_ranges  # noqa: E402
from pfp_rl.study import default_checkpoint  # noqa: E402
from pfp_rl.training.checkpoint import load_model  # noqa: E402

LARGE_PLANNER = dict(num_candidates=64, top_k=8, optim_steps=3, horizon=10)


def planner_defaults() -> dict[str, Any]:
    """PlanningPolicy's keyword defaults, read from its signature (so the table names what ran)."""
    sig = inspect.signature(PlanningPolicy.__init__)
    return {name: p.default for name, p in sig.parameters.items()
            if p.default is not inspect.Parameter.empty and name in
            ("planner", "horizon", "optim_steps", "num_candidates", "top_k", "latent")}


def preset_policies(config: PFPConfig, env) -> dict[str, Any]:
    """Fresh models of ``config``: the imitation policy and the planners (see the module docstring)."""
    imitation = ImitationPolicy.for_env(build_model(config), env)
    planning_model = build_model(config.replace(future={"action_conditioning": True}))
    policies = {"imitation": imitation, "planning_cem": PlanningPolicy(planning_model),
                "planning_cem_large": PlanningPolicy(planning_model, **LARGE_PLANNER)}
    odometry_model = build_model(config)
    if odometry_model.io.odometry and odometry_model.present_path is not None:
        policies["planning_odometry"] = PlanningPolicy.for_env(odometry_model, env)
        prior = ImitationPolicy.for_env(build_model(config), env)
        policies["planning_odometry_prior"] = PlanningPolicy.for_env(odometry_model, env, prior=prior)
    return policies


def shipped_policies(shipped: dict[str, Any], env) -> dict[str, Any]:
    """``pfp-rl drive``'s imitation and plan policies with their defaults on the shipped checkpoints."""
    reward = SceneReward.from_bev_spec(env.session.spec)
    return {"imitation_shipped": make_policy("imitation", shipped["policy"], env),
            "planning_shipped": make_policy("plan", shipped["model"], env, reward=reward, prior=shipped["policy"])}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = base_parser(__doc__.splitlines()[0], default_out="decision_latency.json")
    parser.add_argument("--scenario", default="highway")
    parser.add_argument("--frame-rate", type=int, default=5, help="the env's policy frequency, Hz")
    parser.add_argument("--shipped", action="store_true", help="time drive's imitation and plan policies on the "
                        "shipped checkpoints, not the preset's fresh models")
    args = parse(parser, argv)
    repeats = repeats_of(args)
    config = PFPConfig.preset(args.preset)
    shipped = {role: load_model(default_checkpoint(role)) for role in ("model", "policy")} if args.shipped else {}
    image_size = tuple((shipped["model"].io.data if shipped else config.data).image_size)
    env = make_highway_env(args.scenario, image_size=image_size, frame_rate=args.frame_rate)
    ranges = action_ranges(env)
    frame_rate = float(ranges.get("frame_rate", args.frame_rate))
    budget = 1.0 / frame_rate
    obs = env.reset()
    obs.set(keys.IS_INIT, torch.zeros((), dtype=torch.bool))
    obs = obs.select(keys.PIXELS, keys.COMMAND, keys.SPEED, keys.STEERING, keys.IS_INIT)

    torch.manual_seed(0)
    policies = shipped_policies(shipped, env) if shipped else preset_policies(config, env)
    # Fill the frame histories (the first call of an episode repeats the first frame).
    for policy in policies.values():
        first = obs.clone()
        first.set(keys.IS_INIT, torch.ones((), dtype=torch.bool))
        policy(first)
    action = torch.zeros(2)

    def env_step() -> None:
        env.step(obs.clone(False).set(keys.ACTION, action))

    fns = {name: (lambda policy=policy: policy(obs.clone(False))) for name, policy in policies.items()}
    fns["env_step"] = env_step
    timings = interleaved(fns, repeats=repeats, min_time=0.0)
    env.close() if hasattr(env, "close") else None
    results: dict[str, Any] = {
        "preset": None if args.shipped else args.preset, "shipped": args.shipped, "scenario": args.scenario,
        "policy_frequency_hz": frame_rate,
        "budget_s": budget, "planner": planner_defaults(), "large_planner": LARGE_PLANNER, "timings": timings,
        "latency_s": {name: t.median for name, t in timings.items()},
        "of_budget": {name: t.median / budget for name, t in timings.items()},
        "real_time": {name: t.median < budget for name, t in timings.items() if name != "env_step"},
    }
    rows = [{"candidate": name, "ms": t.median * 1e3, "iqr_ms": (t.q75 - t.q25) * 1e3,
             "of_budget": t.median / budget, "decisions/s": 1 / t.median} for name, t in timings.items()]
    models = "the shipped checkpoints" if args.shipped else f"preset {args.preset!r}"
    print_table(f"Decision latency, {models}, {args.scenario} at {frame_rate:g} Hz (budget "
                f"{budget * 1e3:.0f} ms), {repeats} repeats (medians); CEM {results['planner']}, large {LARGE_PLANNER}", rows)
    path = write_json(args.out, benchmark="decision_latency", args=args, results=results)
    print(f"\nwrote {path}")
    return results


if __name__ == "__main__":
    main()
