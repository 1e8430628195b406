"""The presets of :meth:`pfp_rl.config.PFPConfig.preset`: ``debug`` (tiny, for tests), ``cpu``
(trainable on 2 CPU cores at 64x64) and ``paper`` (the paper's sizes, appendix A.2).

Each preset is data: per config part, the fields that differ from that part's defaults. This module
imports nothing of pfp_rl, so :mod:`pfp_rl.config` reads it without an import cycle.
"""
from __future__ import annotations

from typing import Any

EGO_CLASS = 4
"""The ego's class in ``pfp_rl.envs.bev.CLASSES`` (not imported: presets load without highway-env)."""

PRESET_PARTS: dict[str, dict[str, dict[str, Any]]] = {
    "debug": dict(
        data=dict(image_size=(32, 32), past_frames=3, future_frames=4, control_horizon=3),
        perception=dict(stage_channels=(8, 16), out_channels=16, motion_channels=4),
        dynamics=dict(channels=(12, 16), residual_convs=1),
        distribution=dict(latent_dim=4, channels=(8, 8)),
        future=dict(layers=2, residual_convs=1),
        decoder=dict(channels=(8, 8, 4)),
        control=dict(conv_channels=(8, 8), trunk=(32,), branch=(16,)),
        train=dict(batch_size=2, steps=4, eval_every=2, checkpoint_every=2, log_every=1),
    ),
    "cpu": dict(
        data=dict(image_size=(64, 64), past_frames=5, future_frames=10, control_horizon=5),
        perception=dict(stage_channels=(16, 32, 64), out_channels=64, motion_channels=16),
        dynamics=dict(channels=(32, 36, 40, 44), residual_convs=1),
        distribution=dict(latent_dim=16, channels=(32, 32)),
        future=dict(layers=3, residual_convs=1),
        # The recipe of issue 11 (docs/LEARNING.md has each choice's A/B): the future is the present frame's
        # own prediction (heads on the finer stage-1 features) warped along the predicted flow, which adds
        # the ego's rigid motion, and corrected from g; the ego (class 4 of pfp_rl.envs.bev.CLASSES) is pinned.
        # The flow starts from the ego's odometry: the rigid motion its last applied speed and steering give
        # (known at t, not the next frame's control the ego has yet to choose), as calibrated before the first
        # step; the ego's logit stays the present frame's (no trail behind it), and so do all logits on its
        # pixels. The depth stays in place (only corrected): our depth label is a free-space range along
        # bearings from the ego, a field of the view. Each future frame's log-depth is half that and half the depth
        # label's ray cast of the frame's own predicted segmentation (the depth moves with the predicted scene), and
        # the flow the present moves along is the odometry's alone: the flow decoded from g won at the junctions and
        # lost on every scenario it was not trained on (docs/LEARNING.md, "Depth cast from the predicted scene"). The ego
        # covers exactly the present frame's argmax pixels of it in every future frame (no halo; "The ego's halo").
        decoder=dict(channels=(16, 16, 8), present_path="warp", pinned_class=EGO_CLASS, present_stage=1,
                     rigid_flow=True, odometry=True, freeze_odometry=True, odometry_controls="last",
                     pin_segmentation=True, pin_footprint=True, pin_argmax=True, warp_depth=False,
                     depth_cast_weight=0.5, learned_flow=False),
        # Control in the units of the expert data (speed 6.3 +- 2.6 m/s, steering std 0.2 rad, measured on
        # the intersection + roundabout training sets), its gradient kept out of the shared trunk.
        control=dict(conv_channels=(32, 16), trunk=(256, 128), branch=(64, 16), speed_offset=6.3,
                     speed_scale=2.6, steering_scale=0.2, detach_dynamics=True),
        # A CPU budget of an hour, not the paper's 200k steps: lr 1e-3, and 2000 single-frame pre-training
        # steps, where the held-out single-frame mIoU of the stage-1 heads stops rising (0.90 at 1500, 0.92
        # at 2750; docs/LEARNING.md).
        train=dict(lr=1e-3, batch_size=8, steps=4000, pretrain_steps=2000, pretrain_keep_best=True, eval_every=250,
                   checkpoint_every=250, log_every=25),
    ),
    "paper": dict(
        data=dict(image_size=(224, 480), past_frames=5, future_frames=10, control_horizon=5),
        perception=dict(stage_channels=(64, 128, 256), blocks_per_stage=2, out_channels=128, motion_channels=32),
        dynamics=dict(channels=(80, 88, 96, 104), residual_convs=4),
        distribution=dict(latent_dim=16, channels=(52, 52)),
        future=dict(layers=5, residual_convs=3),
        decoder=dict(channels=(32, 32, 16)),
        train=dict(batch_size=4, steps=200_000, eval_every=5000, checkpoint_every=5000, log_every=100),
    ),
}
"""Per preset, per config part, the fields that differ from the part's defaults."""

SHIPPED_DECODER_SWITCHES: dict[str, Any] = {"vehicle_motion": True, "forecast_stopped_speed": 1.5}
"""The weight-free decoder options the shipped ``cpu.pt`` is exported with after its training and fit (README, "The
shipped model"; docs/LEARNING.md, "Other cars at their own velocity" and "A slow ego stays slow"); ``pfp-rl
demo`` exports its model so too."""

__all__ = ["EGO_CLASS", "PRESET_PARTS", "SHIPPED_DECODER_SWITCHES"]
