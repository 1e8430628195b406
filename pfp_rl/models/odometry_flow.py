"""The ego's present motion from its own speed and steering (odometry): our departure from the paper, issue 11.

In an ego-centred, heading-aligned bird's-eye view the static scene moves by the inverse of the ego's
motion. A car knows that motion from its speedometer and steering angle, as FIERY and MILE give their
models the ego's motion; the paper's model sees only images. Measured on 64 tuning windows
(``benchmarks/flow_bounds.py``, docs/LEARNING.md): the rigid flow of the speed and steering applied over a
frame explains that frame's flow labels on static pixels to 0.23-0.26 px, where the previous model, which
reads only images, was at 1.01 px at +0.2 s.

Under the kinematic bicycle model highway-env drives, the motion over one frame is linear in
``speed`` and ``speed * tan(steering)`` (translation along the heading; heading change and lateral
slip), with coefficients set by the frame rate, the metres per pixel, the vehicle's length and where
the ego sits in the view. :class:`OdometryFlow` holds that 2 -> 3 linear map; :meth:`OdometryFlow.calibrate_`
fits it in closed form to the rigid part of the flow labels of training data (least squares, static
pixels only), so nothing about the camera is hard-coded, and it then trains with the rest of the model.
"""
from __future__ import annotations

import torch
from torch import nn

from pfp_rl.models.layers import flatten_batch, unflatten_batch
from pfp_rl.models.rigid_flow import fit_rigid_motion, rigid_flow_field

__all__ = ["OdometryFlow", "odometry_features"]


def odometry_features(speed: torch.Tensor, steering: torch.Tensor) -> torch.Tensor:
    """``(speed, speed * tan(steering))``: what the rigid motion of one frame is linear in.

    Shapes:
        speed [*, 1] m/s, steering [*, 1] rad -> [*, 2]

    Examples:
        >>> odometry_features(torch.tensor([[2.0]]), torch.tensor([[0.0]])).tolist()
        [[2.0, 0.0]]
    """
    return torch.cat([speed, speed * torch.tan(steering)], dim=-1)


class OdometryFlow(nn.Module):
    """From the speed and steering applied over a frame to the flow of the static scene over that frame.

    Args:
        output_size: (H, W) of the flow field.
        trainable: whether training moves the map after :meth:`calibrate_` has fitted it (else it stays
            as calibrated: ``decoder.freeze_odometry``).

    The map starts at zero (no motion) until :meth:`calibrate_` fits it.

    Shapes:
        speed [*, 1], steering [*, 1] -> flow [*, 2, H, W] (pixels, channel 0 = column, as the labels)

    Examples:
        >>> head = OdometryFlow(output_size=(4, 4))
        >>> head(torch.tensor([[5.0]]), torch.tensor([[0.1]])).abs().max().item()
        0.0
    """

    def __init__(self, *, output_size: tuple[int, int], trainable: bool = True) -> None:
        super().__init__()
        self.output_size = tuple(output_size)
        self.motion = nn.Linear(2, 3, bias=False)  # at rest the view does not move
        nn.init.zeros_(self.motion.weight)
        self.motion.weight.requires_grad_(trainable)

    def forward(self, speed: torch.Tensor, steering: torch.Tensor) -> torch.Tensor:
        flat, lead = flatten_batch(odometry_features(speed, steering), 1)
        return unflatten_batch(rigid_flow_field(self.motion(flat), self.output_size), lead)

    @torch.no_grad()
    def calibrate_(self, speed: torch.Tensor, steering: torch.Tensor, flow: torch.Tensor,
                   static: torch.Tensor) -> torch.Tensor:
        """Fit the map to flow labels in closed form; returns the mean end-point error of the fit's rigid
        motions on the static pixels, in pixels.

        Args:
            speed, steering: applied over the frames whose motion is given.
            flow: the flow labels of that motion (on the pixels of the frame it starts from).
            static: where the scene is static and the flow valid (no vehicle, ego or obstacle).

        Shapes:
            speed [N, 1], steering [N, 1], flow [N, 2, H, W], static [N, H, W] bool -> []
        """
        if tuple(flow.shape[-2:]) != self.output_size:
            raise ValueError(f"OdometryFlow.calibrate_ got flow of size {tuple(flow.shape[-2:])}; the model predicts "
                             f"{self.output_size}.")
        usable = static.flatten(1).sum(1) >= 3  # three pixels fix a rigid motion
        if usable.sum() < 2:
            raise ValueError("OdometryFlow.calibrate_ needs at least two frames with static pixels; got "
                             f"{int(usable.sum())} of {flow.shape[0]}.")
        speed, steering, flow, static = speed[usable], steering[usable], flow[usable], static[usable]
        motions = fit_rigid_motion(flow, static)  # [N, 3]
        features = odometry_features(speed.float(), steering.float())
        self.motion.weight.copy_(torch.linalg.lstsq(features, motions).solution.T)
        fitted = rigid_flow_field(self.motion(features), self.output_size)
        error = torch.linalg.vector_norm(fitted - flow, dim=-3)
        return error[static].mean()
