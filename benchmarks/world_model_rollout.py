"""Benchmark 3: imagined rollouts of PFPWorldModelEnv, its torchrl overhead, and torchrl's DreamerEnv.

For each batch size (default 1 and 64) and horizon H (default 15), timed interleaved in one process
under ``torch.inference_mode``, each from an already reset state with random actions in [-1, 1]:

* ``pfp_env``: ``PFPWorldModelEnv.rollout(H, auto_reset=False)`` (predictor step, the three
  decoders, the scene reward, done);
* ``pfp_env_planner``: the env as :class:`~pfp_rl.policies.PlanningPolicy` builds it: segmentation
  and flow decoded for the reward, not kept in the observation (``observe_predictions=False``);
* ``pfp_direct``: the same modules called in a plain Python loop of H steps, no torchrl env layer;
* ``dreamer_env``: torchrl's ``DreamerEnv`` with the default Dreamer sizes (``RSSMPrior`` 200/200/30,
  reward MLP 2 x 400, as ``torchrl.trainers.helpers.models.make_dreamer`` builds them);
* ``dreamer_direct``: Dreamer's prior + reward in a plain loop.

Reported: env steps per second (batch elements x steps / s), the env-layer overhead
``env / direct`` of both (goal of issue 7: PFP under 1.5x at batch 64; the planner's env is compared
with a direct loop decoding the same two heads), and each model's parameters
and FLOPs per env step of one batch element.

    python benchmarks/world_model_rollout.py
    python benchmarks/world_model_rollout.py --quick --preset debug
"""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, Callable

import torch
from tensordict import TensorDict
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.common import (  # noqa: E402
    base_parser,
    count_flops,
    interleaved,
    parameter_count,
    parse,
    print_table,
    repeats_of,
    write_json,
)
from pfp_rl import keys  # noqa: E402
from pfp_rl.config import PFPConfig  # noqa: E402
from pfp_rl.data.synthetic import random_batch  # noqa: E402
from pfp_rl.envs.world_model import PFPWorldModelEnv  # noqa: E402
from pfp_rl.models import build_model  # noqa: E402

DREAMER_STATE, DREAMER_BELIEF, DREAMER_MLP = 30, 200, 400


def make_dreamer_env(action_dim: int = 2):
    """torchrl's DreamerEnv with Dreamer's default sizes; returns (env, prior, reward)."""
    from torchrl.data import Bounded, Composite, Unbounded
    from torchrl.envs.model_based.dreamer import DreamerEnv
    from torchrl.modules import MLP, SafeModule, SafeSequential, WorldModelWrapper
    from torchrl.modules.models.model_based import RSSMPrior

    action_spec = Bounded(-1.0, 1.0, (action_dim,))
    prior = RSSMPrior(action_spec, hidden_dim=DREAMER_BELIEF, rnn_hidden_dim=DREAMER_BELIEF, state_dim=DREAMER_STATE,
                      action_dim=action_dim)
    reward = MLP(in_features=DREAMER_STATE + DREAMER_BELIEF, out_features=1, depth=2, num_cells=DREAMER_MLP,
                 activation_class=nn.ELU)
    transition = SafeSequential(SafeModule(prior, in_keys=["state", "belief", "action"],
                                           out_keys=["_", "_", "state", "belief"]))
    reward_model = SafeModule(reward, in_keys=["state", "belief"], out_keys=["reward"])
    env = DreamerEnv(WorldModelWrapper(transition, reward_model), prior_shape=torch.Size([DREAMER_STATE]),
                     belief_shape=torch.Size([DREAMER_BELIEF]))
    env.observation_spec = Composite(state=Unbounded((DREAMER_STATE,)), belief=Unbounded((DREAMER_BELIEF,)))
    env.action_spec = action_spec
    env.reward_spec = Unbounded((1,))
    env.state_spec = Composite(state=Unbounded((DREAMER_STATE,)), belief=Unbounded((DREAMER_BELIEF,)))
    return env, prior, reward


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = base_parser(__doc__.splitlines()[0], default_out="world_model_rollout.json")
    parser.add_argument("--horizon", type=int, default=None, help="imagined steps H (default 15)")
    parser.add_argument("--batches", type=int, nargs="+", default=None, help="batch sizes (default 1 64)")
    args = parse(parser, argv)
    repeats = repeats_of(args)
    horizon = args.horizon or (3 if args.quick else 15)
    batches = args.batches or ([1, 4] if args.quick else [1, 64])
    config = PFPConfig.preset(args.preset).replace(future={"action_conditioning": True})
    torch.manual_seed(0)
    model = build_model(config).eval()
    env = PFPWorldModelEnv(model)
    planner_env = PFPWorldModelEnv(model, outputs=("segmentation", "flow"), observe_predictions=False)
    step_module = env.world_model  # ImaginationStep -> SceneReward -> done, on tensors via TensorDict keys
    imagination, reward = step_module[0].module, step_module[1].module
    dreamer_env, prior, dreamer_reward = make_dreamer_env(config.future.action_dim)
    action_dim = config.future.action_dim

    results: dict[str, Any] = {
        "preset": args.preset, "horizon": horizon, "batches": batches,
        "parameters": {
            "pfp_total": parameter_count(model),
            "pfp_per_step_modules": parameter_count(imagination) + parameter_count(reward),
            "dreamer_per_step_modules": parameter_count(prior) + parameter_count(dreamer_reward),
        },
        "per_batch": {},
    }
    rows = []
    with torch.inference_mode():
        for batch in batches:
            context = random_batch(config, batch, frames=config.data.past_frames)
            context = context.select(keys.PIXELS, keys.SPEED, keys.STEERING)  # odometry models read the last two
            state = env.reset(context.clone())
            planner_state = planner_env.reset(context.clone())
            actions = torch.rand(horizon, batch, action_dim) * 2 - 1
            d_state = TensorDict(state=torch.zeros(batch, DREAMER_STATE), belief=torch.zeros(batch, DREAMER_BELIEF),
                                 batch_size=[batch])
            d_state = dreamer_env.reset(d_state)

            def env_rollout(world: PFPWorldModelEnv, start: TensorDict) -> Callable[[], Any]:
                return lambda: world.rollout(horizon, tensordict=start.clone(False), auto_reset=False,
                                             break_when_any_done=False)

            def direct(world: PFPWorldModelEnv, start: TensorDict) -> Callable[[], Any]:
                step = world.world_model[0].module  # its outputs end with the flow the reward reads

                def run() -> None:
                    hidden, latent = start.get(keys.HIDDEN), start.get(keys.LATENT)
                    for i in range(horizon):
                        hidden, segmentation, *_, flow = step(hidden, latent, actions[i])
                        reward(segmentation, flow)
                return run

            def dreamer_env_rollout() -> None:
                dreamer_env.rollout(horizon, tensordict=d_state.clone(False), auto_reset=False,
                                    break_when_any_done=False)

            def dreamer_direct() -> None:
                s, b = d_state.get("state"), d_state.get("belief")
                for i in range(horizon):
                    _, _, s, b = prior(s, b, actions[i])
                    dreamer_reward(s, b)

            fns: dict[str, Callable[[], Any]] = {"pfp_env": env_rollout(env, state), "pfp_direct": direct(env, state),
                                                 "pfp_env_planner": env_rollout(planner_env, planner_state),
                                                 "pfp_direct_planner": direct(planner_env, planner_state),
                                                 "dreamer_env": dreamer_env_rollout, "dreamer_direct": dreamer_direct}
            flops = {name: count_flops(fn) / (horizon * batch) for name, fn in fns.items()}
            timings = interleaved(fns, repeats=repeats)
            steps_per_s = {name: batch * horizon / t.median for name, t in timings.items()}
            per = {
                "timings": timings,
                "env_steps_per_s": steps_per_s,
                "flops_per_step": flops,
                "pfp_env_overhead": timings["pfp_env"].median / timings["pfp_direct"].median,
                "pfp_planner_env_overhead": timings["pfp_env_planner"].median / timings["pfp_direct_planner"].median,
                "dreamer_env_overhead": timings["dreamer_env"].median / timings["dreamer_direct"].median,
                "pfp_vs_dreamer_time": timings["pfp_env"].median / timings["dreamer_env"].median,
            }
            results["per_batch"][str(batch)] = per
            overhead = {"pfp_env": per["pfp_env_overhead"], "pfp_env_planner": per["pfp_planner_env_overhead"],
                        "dreamer_env": per["dreamer_env_overhead"]}
            for name in fns:
                rows.append({"batch": batch, "candidate": name, "ms/rollout": timings[name].median * 1e3,
                             "steps/s": steps_per_s[name], "MFLOP/step": flops[name] / 1e6,
                             "env/direct": overhead.get(name, "")})
    goal_batch = str(max(batches))
    results["goal"] = {"batch": int(goal_batch), "overhead_below": 1.5,
                       "overhead": results["per_batch"][goal_batch]["pfp_env_overhead"]}
    results["goal_met"] = results["goal"]["overhead"] < 1.5
    p = results["parameters"]
    print_table(f"Imagined rollouts H={horizon}, preset {args.preset!r}, {repeats} repeats (medians); parameters: "
                f"PFP {p['pfp_total']:,} ({p['pfp_per_step_modules']:,} per step), Dreamer per step "
                f"{p['dreamer_per_step_modules']:,}", rows)
    path = write_json(args.out, benchmark="world_model_rollout", args=args, results=results)
    print(f"\nwrote {path}")
    return results


if __name__ == "__main__":
    main()
