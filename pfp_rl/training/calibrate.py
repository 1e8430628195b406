"""Fit the odometry's map to the training data before the first step (``decoder.odometry``, issue 11).

:meth:`~pfp_rl.models.odometry_flow.OdometryFlow.calibrate_` is a closed-form least-squares fit; this
module feeds it the flow labels of a few training batches with the speed and steering that produced them,
and the pixels of moving classes (vehicles, the ego, obstacles) left out, since only the static scene moves
rigidly with the ego.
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
def calibrate_odometry(odometry: OdometryFlow, sample: Callable[[], TensorDictBase], *, controls_index: int,
                       batches: int = 16) -> float:
    """Fit ``odometry`` (a model's ``parts["odometry"]``) to the motion that the speed and steering of frame
    ``controls_index`` = c produce, on ``batches`` batches from ``sample``; returns the fit's mean end-point
    error on the static pixels (pixels).

    A dataset's frame c holds the controls applied from c to c+1, and a sampled frame's flow label is the
    displacement that leads to it (:func:`pfp_rl.data.sampling.flows_into_frames`): the fit pairs frame c's
    controls with frame c+1's flow, on frame c's static pixels, whichever frame the model reads
    (``decoder.odometry_controls``): the map is the physical one, and a model reading the last controls
    (c = t-1) predicts with it that the ego keeps doing what it did.
    """
    c = controls_index
    speed, steering, flow, static = [], [], [], []
    for _ in range(batches):
        batch = sample()
        seg = batch.get(keys.SEGMENTATION)[:, c]
        moving = torch.zeros_like(seg, dtype=torch.bool)
        for k in MOVING_CLASSES:
            moving |= seg == k
        speed.append(batch.get(keys.SPEED)[:, c])
        steering.append(batch.get(keys.STEERING)[:, c])
        flow.append(batch.get(keys.FLOW)[:, c + 1].float())
        static.append(batch.get(keys.FLOW_VALID)[:, c + 1, 0].bool() & ~moving & (seg >= 0))
    device = odometry.motion.weight.device
    return float(odometry.calibrate_(*(torch.cat(x).to(device) for x in (speed, steering, flow, static))))
