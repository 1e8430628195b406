"""Conditional imitation learning from an expert replay buffer in a plain torchrl training loop.

The replay buffer of 01_collect_with_collector.py is sampled as sequences of S = T + N_f frames of
one episode (SliceSampler on ("collector", "traj_ids")); ConditionalImitationLoss trains the model's
control head on the expert's speed and steering, branch by command (Codevilla et al.); an Adam
optimiser steps and a torchrl CSVLogger records the loss.

    python examples/01_collect_with_collector.py --frames 400 --out data/rb
    python examples/02_conditional_imitation.py --data data/rb --steps 200 --logdir logs
"""
from __future__ import annotations

import argparse

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer, SliceSampler
from torchrl.record.loggers import CSVLogger

from pfp_rl.config import PFPConfig
from pfp_rl.losses import ConditionalImitationLoss
from pfp_rl.model import build_model


def main(argv: list[str] | None = None) -> float:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", default="data/expert_rb", help="replay buffer saved by example 01")
    parser.add_argument("--preset", default="debug", help="model preset (image size must match the data)")
    parser.add_argument("--steps", type=int, default=100, help="optimisation steps")
    parser.add_argument("--batch-size", type=int, default=4, help="sequences per batch")
    parser.add_argument("--lr", type=float, default=3e-4)
    parser.add_argument("--logdir", default="logs", help="CSVLogger folder")
    args = parser.parse_args(argv)

    cfg = PFPConfig.preset(args.preset)
    s = cfg.data.sequence_length
    frames = TensorDict.load_memmap(args.data)
    sampler = SliceSampler(slice_len=s, traj_key=("collector", "traj_ids"), strict_length=True, truncated_key=None)
    buffer = ReplayBuffer(storage=LazyTensorStorage(len(frames)), sampler=sampler, batch_size=args.batch_size * s)
    buffer.extend(frames)

    model = build_model(cfg, latent_source="present")  # any actor writing ("control", ...) works
    loss_fn = ConditionalImitationLoss(model, present_index=cfg.data.present_index,
                                       control_horizon=cfg.data.control_horizon)
    optimiser = torch.optim.Adam(loss_fn.parameters(), lr=args.lr)
    logger = CSVLogger(exp_name="conditional_imitation", log_dir=args.logdir)

    for step in range(args.steps):
        batch = buffer.sample().reshape(args.batch_size, s)  # one episode slice per row
        batch.batch_size = batch.batch_size[:1]  # batch [B], time in the first feature dim
        loss = loss_fn(batch)["loss_control"]
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        logger.log_scalar("loss_control", loss.item(), step=step)
    print(f"{args.steps} steps, last loss_control {loss.item():.4f}; log in {args.logdir}/conditional_imitation")
    return loss.item()


if __name__ == "__main__":
    main()
