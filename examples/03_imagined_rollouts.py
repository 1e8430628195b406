"""K sampled futures of one context, imagined by PFPWorldModelEnv.rollout, saved as a picture.

A few frames of the expert driving an intersection are the context; resetting the world-model env
on K copies of it draws K latents from the present distribution, so each row of the picture is one
plausible future (predicted segmentation, N_f steps), all with the same ego action.

    python examples/03_imagined_rollouts.py --samples 6          # the shipped model, pfp_rl/assets/cpu.pt
    python examples/03_imagined_rollouts.py --checkpoint runs/cpu/checkpoints/latest.pt
"""
from __future__ import annotations

import argparse

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from pfp_rl import keys  # noqa: E402
from pfp_rl.training.checkpoint import load_model  # noqa: E402
from pfp_rl.envs import PFPWorldModelEnv, SceneReward, frames_from_transitions, make_highway_env  # noqa: E402
from pfp_rl.evaluation.palette import colour_classes, legend_handles  # noqa: E402
from pfp_rl.study import default_checkpoint  # noqa: E402


def main(argv: list[str] | None = None) -> torch.Tensor:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", default=str(default_checkpoint("model")),
                        help="trained model (default: the shipped one, as `pfp-rl eval` uses)")
    parser.add_argument("--scenario", default="intersection")
    parser.add_argument("--samples", type=int, default=4, help="K futures")
    parser.add_argument("--steps", type=int, default=None, help="imagined steps (default N_f)")
    parser.add_argument("--steering", type=float, default=0.0, help="normalised steering the ego keeps, in [-1, 1]")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="imagined_futures.png")
    args = parser.parse_args(argv)

    model = load_model(args.checkpoint).eval()
    data = model.io.data
    steps = args.steps or data.future_frames

    env = make_highway_env(args.scenario, image_size=data.image_size, expert=True, seed=args.seed)
    # the context: T real frames, in the dataset's layout (frame i's speed and steering [T, 1], which an
    # odometry model reads, are those applied from frame i to i + 1, and the command [T], which a model that
    # forecasts the ego's controls reads); K copies for K latents
    past = frames_from_transitions(env.rollout(data.past_frames, break_when_any_done=False))
    context = TensorDict({key: past[key] for key in (keys.PIXELS, keys.SPEED, keys.STEERING, keys.COMMAND)})
    context = context.expand(args.samples)

    torch.manual_seed(args.seed)
    world = PFPWorldModelEnv(model, reward=SceneReward.from_bev_spec(env.session.spec))
    action = torch.tensor([0.0, args.steering]).expand(args.samples, 2)
    with torch.no_grad():
        futures = world.rollout(steps, policy=lambda td: td.set(keys.ACTION, action), auto_reset=False,
                                tensordict=world.reset(context), break_when_any_done=False)
    segmentation = futures["next", "prediction", "segmentation"].argmax(-3)  # [K, steps, H, W]

    fig, axes = plt.subplots(args.samples, steps + 1, figsize=(1.4 * (steps + 1), 1.4 * args.samples), squeeze=False)
    for k in range(args.samples):
        axes[k, 0].imshow(past[keys.PIXELS][-1].permute(1, 2, 0).numpy())
        for i in range(steps):
            axes[k, i + 1].imshow(colour_classes(segmentation[k, i], data.num_classes), interpolation="nearest")
            if k == 0:
                axes[k, i + 1].set_title(f"+{(i + 1) / data.frame_rate:.1f} s", fontsize=8)
        axes[k, 0].set_ylabel(f"sample {k}", fontsize=8)
    axes[0, 0].set_title("present", fontsize=8)
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(f"{args.samples} imagined futures", fontsize=8)
    fig.legend(handles=legend_handles(data.num_classes), loc="upper center", bbox_to_anchor=(0.5, 0.08), ncol=6,
               fontsize=7, frameon=False)
    fig.savefig(args.out, dpi=80, bbox_inches="tight")
    print(f"{args.samples} futures x {steps} steps -> {args.out}")
    return segmentation


if __name__ == "__main__":
    main()
