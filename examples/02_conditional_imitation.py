"""Conditional imitation learning from an expert replay buffer in a plain torchrl training loop.

The replay buffer of 01_collect_with_collector.py is sampled as windows of T + N_c - 1 frames of one
episode (SliceSampler on ("collector", "traj_ids")): all that the control loss reads. A fresh control
head on top of the shipped world model (pfp_rl/assets/cpu.pt, frozen) learns the expert's speed and
steering, branch by command (Codevilla et al.), with ConditionalImitationLoss, Adam and a torchrl
CSVLogger. The loss on a few fixed windows is printed before and after, so you see the head learn.

    python examples/01_collect_with_collector.py --frames 400 --out data/rb
    python examples/02_conditional_imitation.py --data data/rb --steps 200 --logdir logs
"""
from __future__ import annotations

import argparse

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer, SliceSampler
from torchrl.record.loggers import CSVLogger

from pfp_rl import ConditionalImitationLoss, PFPModel, load_model
from pfp_rl.policies.imitation_training import with_new_control_head
from pfp_rl.study import default_checkpoint


def sequence_buffer(path: str, *, sequence_length: int, batch_size: int) -> ReplayBuffer:
    """Example 01's frames in a replay buffer whose samples are ``batch_size`` windows of one episode each."""
    frames = TensorDict.load_memmap(path)
    sampler = SliceSampler(slice_len=sequence_length, traj_key=("collector", "traj_ids"), strict_length=True,
                           truncated_key=None)
    buffer = ReplayBuffer(storage=LazyTensorStorage(len(frames)), sampler=sampler,
                          batch_size=batch_size * sequence_length)
    buffer.extend(frames)
    return buffer


def sample_windows(buffer: ReplayBuffer, sequence_length: int) -> TensorDict:
    """One sample of ``buffer`` as a batch [B] whose entries hold the window's frames [B, S, ...]."""
    batch = buffer.sample()
    batch = batch.reshape(-1, sequence_length)  # one episode slice per row
    batch.batch_size = batch.batch_size[:1]  # time moves into the first feature dim
    return batch


def imitation_loss(model: PFPModel) -> ConditionalImitationLoss:
    """The paper's control loss on the model's perception -> dynamics -> control actor, in its config's units."""
    cfg = model.config
    return ConditionalImitationLoss(model.control_actor(), present_index=cfg.data.present_index,
                                    control_horizon=cfg.data.control_horizon, gamma_control=cfg.loss.gamma_control,
                                    speed_scale=cfg.control.speed_scale, steering_scale=cfg.control.steering_scale)


@torch.no_grad()
def mean_loss(loss_fn: ConditionalImitationLoss, batches: list[TensorDict]) -> float:
    """``loss_control`` averaged over fixed ``batches`` (no gradients)."""
    return sum(loss_fn(batch)["loss_control"].item() for batch in batches) / len(batches)


def main(argv: list[str] | None = None) -> tuple[float, float]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", default="data/expert_rb", help="replay buffer saved by example 01")
    parser.add_argument("--checkpoint", default=None,
                        help="world model to put the new head on (default: the shipped pfp_rl/assets/cpu.pt)")
    parser.add_argument("--steps", type=int, default=200, help="optimisation steps")
    parser.add_argument("--batch-size", type=int, default=4, help="windows per batch")
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--logdir", default="logs", help="CSVLogger folder")
    args = parser.parse_args(argv)

    torch.manual_seed(args.seed)
    model = with_new_control_head(load_model(args.checkpoint or default_checkpoint("model")))  # any actor works
    model.requires_grad_(False)
    head = model.parts["control"]
    head.requires_grad_(True).train()  # the world model stays in eval mode: its BatchNorm statistics are kept
    cfg = model.io.data
    length = cfg.present_index + cfg.control_horizon  # T + N_c - 1 frames: what the control loss reads
    buffer = sequence_buffer(args.data, sequence_length=length, batch_size=args.batch_size)
    loss_fn = imitation_loss(model)
    optimiser = torch.optim.Adam(head.parameters(), lr=args.lr)
    logger = CSVLogger(exp_name="conditional_imitation", log_dir=args.logdir)

    fixed = [sample_windows(buffer, length) for _ in range(4)]  # the same windows before and after
    before = mean_loss(loss_fn, fixed)
    for step in range(args.steps):
        loss = loss_fn(sample_windows(buffer, length))["loss_control"]
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        logger.log_scalar("loss_control", loss.item(), step=step)
    after = mean_loss(loss_fn, fixed)
    print(f"{args.steps} steps: loss_control on {len(fixed) * args.batch_size} fixed windows {before:.3f} -> "
          f"{after:.3f} ({100 * (after - before) / before:+.0f}%); log in {args.logdir}/conditional_imitation")
    return before, after


if __name__ == "__main__":
    main()
