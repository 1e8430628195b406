"""The learning rate along a run: constant by default, a cosine decay to train.lr_final on request."""
from __future__ import annotations

import math

import pytest
import torch

from pfp_rl.config import PFPConfig
from pfp_rl.data.synthetic import random_sampler
from pfp_rl.training.checkpoint import load_checkpoint
from pfp_rl.training.loop import train
from pfp_rl.training.lr_schedule import cosine_lr, set_lr


def test_cosine_decay_by_hand():
    assert cosine_lr(7, steps=10, lr=1e-3, lr_final=None) == 1e-3
    assert cosine_lr(0, steps=10, lr=1e-3, lr_final=1e-4) == pytest.approx(1e-3)
    assert cosine_lr(10, steps=10, lr=1e-3, lr_final=1e-4) == pytest.approx(1e-4)
    assert cosine_lr(25, steps=10, lr=1e-3, lr_final=1e-4) == pytest.approx(1e-4)  # past the end: the final rate
    # a quarter of the way: 1e-4 + 9e-4 * (1 + cos(pi / 4)) / 2
    assert cosine_lr(25, steps=100, lr=1e-3, lr_final=1e-4) == pytest.approx(1e-4 + 9e-4 * (1 + math.sqrt(0.5)) / 2)
    optimizer = torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
    set_lr(optimizer, 0.25)
    assert optimizer.param_groups[0]["lr"] == 0.25


@pytest.mark.parametrize("lr_final", [None, 1e-3])
def test_a_run_steps_at_the_scheduled_rate(tmp_path, lr_final):
    cfg = PFPConfig.preset("debug").replace(train={"steps": 3, "lr": 1e-2, "lr_final": lr_final, "checkpoint_every": 3,
                                                   "eval_every": 3})
    train(cfg, sample=random_sampler(cfg), out=tmp_path, progress=False, device="cpu", tensorboard=False)
    last = load_checkpoint(tmp_path / "checkpoints" / "latest.pt")["optimizer"]["param_groups"][0]["lr"]
    assert last == pytest.approx(1e-2 if lr_final is None else cosine_lr(2, steps=3, lr=1e-2, lr_final=1e-3))


def test_a_rising_final_rate_is_refused():
    with pytest.raises(ValueError, match=r"train.lr_final must be in \(0, train.lr"):
        PFPConfig.preset("debug").replace(train={"lr": 1e-3, "lr_final": 1e-2})
