"""Model-predictive control: torchrl's CEMPlanner over PFPWorldModelEnv drives the real highway env.

At every step the last T real frames are encoded into a world-model state (the present mean as the
latent) and CEM searches action sequences over imagined futures, scored by the predicted scene
(SceneReward: progress minus collision risk and off-road mass); the first action is sent to
highway-env. The model is the shipped action-conditioned one (pfp_rl/assets/cpu_planner.pt), the
planner sizes are those of ``pfp-rl drive --policy plan``, and the ego camera's frames of every
episode are written as a GIF. pfp_rl.policies.PlanningPolicy packages the same loop as a TensorDict
module (``pfp-rl drive --policy plan --prior none --checkpoint pfp_rl/assets/cpu_planner.pt``; the CLI's
default plans on the forecaster cpu.pt, correcting the imitation policy, README "Planning on the forecaster").

    python examples/04_planning.py --scenario intersection --episodes 2 --out planned_drive.gif
"""
from __future__ import annotations

import argparse
import time

import imageio.v2 as imageio
import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type
from torchrl.modules import CEMPlanner

from pfp_rl import keys, load_model
from pfp_rl.envs import PFPWorldModelEnv, SceneReward, make_highway_env
from pfp_rl.policies import FrameHistory, with_init_tracker
from pfp_rl.study import default_checkpoint


def write_gif(path: str, episodes: list[torch.Tensor], *, frame_rate: float, upscale: int = 3) -> None:
    """The ego camera's frames of each episode ([T, 3, H, W] uint8), one after the other, as a looping GIF."""
    frames = torch.cat(episodes).permute(0, 2, 3, 1).numpy()  # [N, H, W, 3]
    frames = np.repeat(np.repeat(frames, upscale, axis=1), upscale, axis=2)
    imageio.mimsave(path, list(frames), duration=1000 / frame_rate, loop=0)


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", default=None,
                        help="action-conditioned model (default: the shipped pfp_rl/assets/cpu_planner.pt)")
    parser.add_argument("--scenario", default="intersection")
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--steps", type=int, default=20, help="steps per episode at most")
    parser.add_argument("--horizon", type=int, default=4, help="imagined frames per candidate")
    parser.add_argument("--candidates", type=int, default=6)
    parser.add_argument("--top-k", type=int, default=2)
    parser.add_argument("--optim-steps", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="planned_drive.gif", help="GIF of the ego camera over every episode")
    args = parser.parse_args(argv)

    torch.manual_seed(args.seed)  # CEM samples its candidates
    model = load_model(args.checkpoint or default_checkpoint("planner"))
    data = model.io.data
    env = with_init_tracker(make_highway_env(args.scenario, image_size=data.image_size, frame_rate=data.frame_rate,
                                             seed=args.seed, command="straight"))
    world = PFPWorldModelEnv(model, reward=SceneReward.from_bev_spec(env.base_env.session.spec),
                             outputs=("segmentation", "flow"), observe_predictions=False)
    planner = CEMPlanner(world, planning_horizon=args.horizon, optim_steps=args.optim_steps,
                         num_candidates=args.candidates, top_k=args.top_k)
    history = FrameHistory(data.past_frames)

    @torch.no_grad()
    def plan(td: TensorDict) -> TensorDict:
        pixels = history.update(td[keys.PIXELS], td["is_init"])  # [T, 3, H, W]
        with set_interaction_type(InteractionType.DETERMINISTIC):  # latent = present mean
            # an odometry model also reads the present speed and steering, one value per context frame
            odometry = {key: td[key].expand(data.past_frames, 1) for key in (keys.SPEED, keys.STEERING)}
            state = world.reset(TensorDict({keys.PIXELS: pixels, **odometry}))
        return td.set(keys.ACTION, planner(state)[keys.ACTION])

    results, camera = [], []
    for episode in range(args.episodes):
        start = time.perf_counter()
        rollout = env.rollout(args.steps, plan, break_when_any_done=True)
        n = rollout.shape[0]
        camera.append(rollout[keys.PIXELS])
        ego = env.base_env.session.ego
        results.append({"episode": episode, "steps": n, "crashed": bool(ego.crashed),
                        "on_road_at_end": bool(ego.on_road), "mean_speed": rollout[keys.SPEED].mean().item(),
                        "s_per_decision": (time.perf_counter() - start) / n})
        print(results[-1])
    write_gif(args.out, camera, frame_rate=data.frame_rate)
    print(f"the ego camera over {args.episodes} planned episode(s) -> {args.out}")
    return results


if __name__ == "__main__":
    main()
