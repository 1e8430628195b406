"""One imagined step of the future predictor and decoders: the world model's transition."""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from pfp_rl.envs.ego_kinematics import EgoKinematics
from pfp_rl.models.decoders import FutureDecoders
from pfp_rl.models.present_path import PresentAnchoredDecoders

PREDICTIONS: tuple[str, ...] = FutureDecoders.HEADS
"""What an imagined step can decode, in this order."""


class AnchoredImaginationStep(nn.Module):
    """One imagined step of a model with a present path: the future feature, then the present frame's
    prediction moved by the composed displacement and corrected (:meth:`PresentAnchoredDecoders.step`).

    Shapes:
        hidden [*, D, C_d, h, w], latent [*, L], the anchor entries ([*, K + 1 | 1 | 2, H, W]),
        displacement [*, 2, H, W], action [*, A] (ignored unless action-conditioned) -> hidden, the
        displacement and the decoded ``outputs``, each [*, C, H, W]
    """

    def __init__(self, predictor: nn.Module, decoders: PresentAnchoredDecoders, *,
                 outputs: Sequence[str] = PREDICTIONS) -> None:
        super().__init__()
        self.predictor, self.decoders = predictor, decoders
        self.outputs = tuple(outputs)

    def forward(self, hidden, latent, present, keep, observed_flow, displacement, action=None):
        g, hidden = self.predictor.step(latent, hidden, action if self.predictor.action_dim else None)
        anchor = {"present": present, "keep": keep, "observed_flow": observed_flow}
        segmentation, depth, flow, displacement = self.decoders.step(g, anchor, displacement, depth="depth" in self.outputs)
        decoded = {"segmentation": segmentation, "depth": depth, "flow": flow}
        return (hidden, displacement, *(decoded[o] for o in self.outputs))


class ForecastEgoImaginationStep(nn.Module):
    """One imagined step of a model that forecasts the ego's controls (``decoder.odometry_controls=
    "predicted"``): step i adds the odometry's flow of the i-th forecast frame to the observed flow (the
    last forecast frame's beyond N_f), then steps as :class:`AnchoredImaginationStep`.

    Shapes:
        as :class:`AnchoredImaginationStep`, plus ego_flows [*, N_f, 2, H, W] (the odometry's flow of each forecast
        frame, computed once at reset) and step [*, 1] (int, the imagined steps so far) -> hidden, the displacement,
        the next step and the decoded ``outputs``
    """

    def __init__(self, predictor: nn.Module, decoders: PresentAnchoredDecoders, *,
                 outputs: Sequence[str] = PREDICTIONS) -> None:
        super().__init__()
        self.anchored = AnchoredImaginationStep(predictor, decoders, outputs=outputs)

    def forward(self, hidden, latent, present, keep, observed_flow, displacement, ego_flows, step, action=None):
        last = ego_flows.shape[-4] - 1
        index = step.long().clamp(max=last).reshape(*step.shape[:-1], 1, 1, 1, 1).expand(*ego_flows.shape[:-4], 1,
                                                                                           *ego_flows.shape[-3:])
        ego = ego_flows.gather(-4, index).squeeze(-4)
        hidden, displacement, *decoded = self.anchored(hidden, latent, present, keep, observed_flow + ego, displacement,
                                                       action)
        return (hidden, displacement, step + 1, *decoded)


class ActionOdometryImaginationStep(nn.Module):
    """One imagined step whose view moves as the action moves the ego: the present path's odometry reads the
    speed and steering the action gives over the frame (:class:`~pfp_rl.envs.ego_kinematics.EgoKinematics`),
    not the last observed ones, and the ego's speed rides along in the state.

    A frame's flow label is the step that leads to it, and frame c's controls produce the flow into frame c+1
    (what ``calibrate_odometry`` fits), so step i's action gives frame t+i's rigid flow. The learned flow
    correction and the pinned ego are the model's, as in :class:`AnchoredImaginationStep`; the future predictor
    reads the action too where it is action-conditioned.

    Shapes:
        hidden [*, D, C_d, h, w], latent [*, L], the anchor entries ([*, K + 1 | 1 | 2, H, W], ``observed_flow``
        without the odometry's), displacement [*, 2, H, W], speed [*, 1] m/s, action [*, 2] -> hidden, the
        displacement, the next frame's speed and the decoded ``outputs``, each [*, C, H, W]
    """

    def __init__(self, predictor: nn.Module, decoders: PresentAnchoredDecoders, kinematics: EgoKinematics, *,
                 outputs: Sequence[str] = PREDICTIONS) -> None:
        super().__init__()
        if decoders.odometry is None or not decoders.warp:
            raise ValueError("Action-driven odometry needs a present path that warps along an odometry flow "
                             "(decoder.present_path, decoder.warp and decoder.odometry all True).")
        self.anchored = AnchoredImaginationStep(predictor, decoders, outputs=outputs)
        self.kinematics = kinematics

    def forward(self, hidden, latent, present, keep, observed_flow, displacement, speed, action):
        frame_speed, steering, next_speed = self.kinematics(action, speed)
        odometry = self.anchored.decoders.odometry
        ego_motion = odometry(frame_speed.to(observed_flow.dtype), steering.to(observed_flow.dtype))
        hidden, displacement, *decoded = self.anchored(hidden, latent, present, keep, observed_flow + ego_motion,
                                                       displacement, action)
        return (hidden, displacement, next_speed, *decoded)


class ImaginationStep(nn.Module):
    """One imagined step with the model's own future predictor and decoders.

    Shapes:
        hidden [*, D, C_d, h, w], latent [*, L], action [*, A] (ignored unless action-conditioned)
        -> hidden [*, D, C_d, h, w] and the decoded ``outputs`` of :data:`PREDICTIONS`, each
        [*, C, H, W]
    """

    def __init__(self, predictor: nn.Module, decoders: nn.Module, *, outputs: Sequence[str] = PREDICTIONS) -> None:
        super().__init__()
        self.predictor, self.decoders = predictor, decoders
        self.outputs = tuple(outputs)

    def forward(self, hidden: torch.Tensor, latent: torch.Tensor, action: torch.Tensor | None = None):
        g, hidden = self.predictor.step(latent, hidden, action if self.predictor.action_dim else None)
        return (hidden, *self.decoders.decode(g, self.outputs))


__all__ = ["PREDICTIONS", "ActionOdometryImaginationStep", "AnchoredImaginationStep", "ForecastEgoImaginationStep",
           "ImaginationStep"]
