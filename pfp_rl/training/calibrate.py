"""Fit the odometry's map to the training data before the first step (``decoder.odometry``, issue 11).

:meth:`~pfp_rl.models.odometry_flow.OdometryFlow.calibrate_` is a closed-form least-squares fit; this
module feeds it the present frames' flow labels of a few training batches, with the speed and steering
of the frame the model reads (``decoder.odometry_controls``), and the pixels of moving classes (vehicles,
the ego, obstacles) left out, since only the static scene moves rigidly with the ego.
"""
from __future__ import annotations

from typing import Callable

import torch
from tensordict import TensorDictBase

from pfp_rl import keys
from pfp_rl.envs.bev import CLASSES
from pfp_rl.models.odometry_flow import OdometryFlow

__all__ = ["MOVING_CLASSES", "calibrate_odometry"]

MOVING_CLASSES = tuple(CLASSES.index(name) for name in ("vehicle", "ego", "obstacle"))
"""Classes whose pixels do not move with the static scene."""


@torch.no_grad()
def calibrate_odometry(odometry: OdometryFlow, sample: Callable[[], TensorDictBase], *, present_index: int,
                       controls_index: int | None = None, batches: int = 16) -> float:
    """Fit ``odometry`` (a model's ``parts["odometry"]``) to the flow label of frame ``present_index`` of
    ``batches`` batches from ``sample``, from the speed and steering of frame ``controls_index`` (default the
    same frame); returns the fit's mean end-point error on the static pixels (pixels).

    Every frame of a window has its speed, steering and flow label (displacement to the next frame). The
    model predicts the present frame's flow from the controls it reads: frame t's (``decoder.odometry_controls
    = "next"``) or frame t-1's (``"last"``).
    """
    t = present_index
    c = t if controls_index is None else controls_index
    speed, steering, flow, static = [], [], [], []
    for _ in range(batches):
        batch = sample()
        seg = batch.get(keys.SEGMENTATION)[:, t]
        moving = torch.zeros_like(seg, dtype=torch.bool)
        for k in MOVING_CLASSES:
            moving |= seg == k
        speed.append(batch.get(keys.SPEED)[:, c])
        steering.append(batch.get(keys.STEERING)[:, c])
        flow.append(batch.get(keys.FLOW)[:, t].float())
        static.append(batch.get(keys.FLOW_VALID)[:, t, 0].bool() & ~moving & (seg >= 0))
    device = odometry.motion.weight.device
    return float(odometry.calibrate_(*(torch.cat(x).to(device) for x in (speed, steering, flow, static))))
