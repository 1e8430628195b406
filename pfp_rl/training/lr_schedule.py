"""The learning rate along a run: constant (the paper's Adam at 3e-4), or a cosine decay to ``train.lr_final``.

A fine-tuning pass at a tenth of the rate after the run (``--init-from --lr 1e-4``) gained on the tuning
windows; a decay inside the run is the one-command form of it (+1.5 points against a constant rate in the
A/B of docs/LEARNING.md, "One command"; it did not reach the fine-tuned weights). The rate is a function of
the step alone, so a resumed run continues on the same curve.

Examples:
    >>> cosine_lr(0, steps=100, lr=1e-3, lr_final=1e-4), cosine_lr(100, steps=100, lr=1e-3, lr_final=1e-4)
    (0.001, 0.0001)
    >>> round(cosine_lr(50, steps=100, lr=1e-3, lr_final=1e-4), 6)  # halfway: the mean of the two
    0.00055
"""
from __future__ import annotations

import math

import torch

__all__ = ["cosine_lr", "set_lr"]


def cosine_lr(step: int, *, steps: int, lr: float, lr_final: float | None) -> float:
    """Adam's rate for optimisation step ``step`` (0-based) of ``steps``: ``lr`` throughout when ``lr_final`` is
    None, else ``lr_final + (lr - lr_final) * (1 + cos(pi * step / steps)) / 2`` (``lr_final`` from ``steps`` on)."""
    if lr_final is None:
        return lr
    progress = min(max(step, 0) / max(steps, 1), 1.0)
    return lr_final + (lr - lr_final) * 0.5 * (1.0 + math.cos(math.pi * progress))


def set_lr(optimizer: torch.optim.Optimizer, lr: float) -> None:
    """Every parameter group of ``optimizer`` at rate ``lr``."""
    for group in optimizer.param_groups:
        group["lr"] = lr
