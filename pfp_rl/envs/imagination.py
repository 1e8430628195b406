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

    Called with keywords (the env maps its keys to them). ``step`` counts the imagined steps so far, so this one
    decodes frame t + step + 1; ``vehicles`` and ``vehicle_velocity`` are the present path's tracked cars
    (``decoder.vehicle_motion``), moved by that horizon.

    Shapes:
        hidden [*, D, C_d, h, w], latent [*, L], the anchor entries ([*, K + 1 | 1 | 2, H, W]),
        displacement [*, 2, H, W], step [*, 1] (int), action [*, A] (ignored unless action-conditioned),
        vehicles [*, N, H, W], vehicle_velocity [*, N, 2] -> hidden, the displacement, the next step and the
        decoded ``outputs``, each [*, C, H, W]
    """

    def __init__(self, predictor: nn.Module, decoders: PresentAnchoredDecoders, *,
                 outputs: Sequence[str] = PREDICTIONS) -> None:
        super().__init__()
        self.predictor, self.decoders = predictor, decoders
        self.outputs = tuple(outputs)

    def forward(self, hidden, latent, present, keep, observed_flow, displacement, step, action=None, vehicles=None,
                vehicle_velocity=None):
        g, hidden = self.predictor.step(latent, hidden, action if self.predictor.action_dim else None)
        anchor = {"present": present, "keep": keep, "observed_flow": observed_flow}
        if vehicles is not None:
            anchor.update(vehicles=vehicles, vehicle_velocity=vehicle_velocity)
        segmentation, depth, flow, displacement = self.decoders.step(g, anchor, displacement, depth="depth" in self.outputs,
                                                                     horizon=step + 1)
        decoded = {"segmentation": segmentation, "depth": depth, "flow": flow}
        return (hidden, displacement, step + 1, *(decoded[o] for o in self.outputs))


class ForecastEgoImaginationStep(nn.Module):
    """One imagined step of a model that forecasts the ego's controls (``decoder.odometry_controls=
    "predicted"``): step i adds the odometry's flow of the i-th forecast frame to the observed flow (the
    last forecast frame's beyond N_f), then steps as :class:`AnchoredImaginationStep`.

    Shapes:
        as :class:`AnchoredImaginationStep`, plus ego_flows [*, N_f, 2, H, W] (the odometry's flow of each forecast
        frame, computed once at reset) -> hidden, the displacement, the next step and the decoded ``outputs``
    """

    def __init__(self, predictor: nn.Module, decoders: PresentAnchoredDecoders, *,
                 outputs: Sequence[str] = PREDICTIONS) -> None:
        super().__init__()
        self.anchored = AnchoredImaginationStep(predictor, decoders, outputs=outputs)

    def forward(self, hidden, latent, present, keep, observed_flow, displacement, step, ego_flows, action=None,
                vehicles=None, vehicle_velocity=None):
        last = ego_flows.shape[-4] - 1
        index = step.long().clamp(max=last).reshape(*step.shape[:-1], 1, 1, 1, 1).expand(*ego_flows.shape[:-4], 1,
                                                                                           *ego_flows.shape[-3:])
        ego = ego_flows.gather(-4, index).squeeze(-4)
        return self.anchored(hidden, latent, present, keep, observed_flow + ego, displacement, step, action, vehicles,
                             vehicle_velocity)


class ActionOdometryImaginationStep(nn.Module):
    """One imagined step whose view moves as the action moves the ego: the present path's odometry reads the
    speed and steering the action gives over the frame (:class:`~pfp_rl.envs.ego_kinematics.EgoKinematics`),
    not the last observed ones, and the ego's speed rides along in the state.

    A frame's flow label is the step that leads to it, and frame c's controls produce the flow into frame c+1
    (what ``calibrate_odometry`` fits), so step i's action gives frame t+i's rigid flow. The learned flow
    correction and the pinned ego are the model's, as in :class:`AnchoredImaginationStep`; the future predictor
    reads the action too where it is action-conditioned.

    Shapes:
        as :class:`AnchoredImaginationStep` (``observed_flow`` without the odometry's), plus speed [*, 1] m/s and
        action [*, 2] -> hidden, the displacement, the next step, the next frame's speed and the decoded
        ``outputs``, each [*, C, H, W]
    """

    def __init__(self, predictor: nn.Module, decoders: PresentAnchoredDecoders, kinematics: EgoKinematics, *,
                 outputs: Sequence[str] = PREDICTIONS) -> None:
        super().__init__()
        if decoders.odometry is None or not decoders.warp:
            raise ValueError("Action-driven odometry needs a present path that warps along an odometry flow "
                             "(decoder.present_path, decoder.warp and decoder.odometry all True).")
        self.anchored = AnchoredImaginationStep(predictor, decoders, outputs=outputs)
        self.kinematics = kinematics

    def forward(self, hidden, latent, present, keep, observed_flow, displacement, step, speed, action, vehicles=None,
                vehicle_velocity=None):
        frame_speed, steering, next_speed = self.kinematics(action, speed)
        odometry = self.anchored.decoders.odometry
        ego_motion = odometry(frame_speed.to(observed_flow.dtype), steering.to(observed_flow.dtype))
        hidden, displacement, step, *decoded = self.anchored(hidden, latent, present, keep, observed_flow + ego_motion,
                                                             displacement, step, action, vehicles, vehicle_velocity)
        return (hidden, displacement, step, next_speed, *decoded)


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
