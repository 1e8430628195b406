"""Model-predictive control: torchrl's CEMPlanner over PFPWorldModelEnv drives the real highway env.

At every step the last T real frames are encoded into a world-model state (the present mean as the
latent) and CEM searches action sequences over imagined futures, scored by the predicted scene
(SceneReward: progress minus collision risk and off-road mass); the first action is sent to
highway-env. pfp_rl.policies.PlanningPolicy packages the same loop as a TensorDict module.

    python examples/04_planning.py --checkpoint CKPT --scenario highway --episodes 3
"""
from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type
from torchrl.modules import CEMPlanner

from pfp_rl import keys
from pfp_rl.checkpoint import load_model
from pfp_rl.config import PFPConfig
from pfp_rl.envs.highway import make_highway_env
from pfp_rl.envs.world_model import PFPWorldModelEnv, SceneReward
from pfp_rl.model import build_model
from pfp_rl.policies import FrameHistory, with_init_tracker


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", default=None, help="action-conditioned model (default: untrained --preset)")
    parser.add_argument("--preset", default="debug")
    parser.add_argument("--scenario", default="highway")
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--steps", type=int, default=20, help="steps per episode at most")
    parser.add_argument("--candidates", type=int, default=32)
    parser.add_argument("--top-k", type=int, default=4)
    parser.add_argument("--optim-steps", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    if args.checkpoint:
        model = load_model(args.checkpoint)
    else:
        print("No --checkpoint: planning over an untrained model's imagination.")
        model = build_model(PFPConfig.preset(args.preset).replace(future={"action_conditioning": True})).eval()
    data = model.config.data

    env = with_init_tracker(make_highway_env(args.scenario, image_size=data.image_size, seed=args.seed,
                                             command="straight"))
    world = PFPWorldModelEnv(model, reward=SceneReward.from_bev_spec(env.base_env.session.spec),
                             outputs=("segmentation", "flow"))
    planner = CEMPlanner(world, planning_horizon=data.future_frames, optim_steps=args.optim_steps,
                         num_candidates=args.candidates, top_k=args.top_k)
    history = FrameHistory(data.past_frames)

    @torch.no_grad()
    def plan(td: TensorDict) -> TensorDict:
        pixels = history.update(td[keys.PIXELS], td["is_init"])  # [T, 3, H, W]
        with set_interaction_type(InteractionType.DETERMINISTIC):  # latent = present mean
            state = world.reset(TensorDict({keys.PIXELS: pixels}))
        return td.set(keys.ACTION, planner(state)[keys.ACTION])

    results = []
    for episode in range(args.episodes):
        start = time.perf_counter()
        rollout = env.rollout(args.steps, plan, break_when_any_done=True)
        n = rollout.shape[0]
        results.append({"episode": episode, "steps": n, "crashed": bool(env.base_env.session.ego.crashed),
                        "mean_speed": rollout[keys.SPEED].mean().item(),
                        "s_per_decision": (time.perf_counter() - start) / n})
        print(results[-1])
    return results


if __name__ == "__main__":
    main()
