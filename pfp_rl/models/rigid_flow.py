"""The ego's own motion as a flow field: a rigid 2D motion of the bird's-eye view (our addition, issue 11).

In an ego-centred, heading-aligned bird's-eye view every static point moves by the same planar rigid
motion between two frames: the inverse of the ego's rotation and translation. That is three numbers
per future frame, not a dense field an 8x8 decoder must learn pixel by pixel. :class:`RigidFlowHead`
regresses them from each future feature g and :func:`rigid_flow_field` turns them into the flow of
every pixel; the dense flow decoder then only adds what moves on its own (other cars).
"""
from __future__ import annotations

import torch
from torch import nn

from pfp_rl.models.layers import flatten_batch, unflatten_batch

__all__ = ["RigidFlowHead", "fit_rigid_motion", "rigid_flow_field"]


def rigid_flow_field(motion: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """The flow of a rigid motion of the image plane about its centre.

    A pixel at ``p`` (column, row) relative to the image centre goes to ``R(angle) p + (dx, dy)``; its
    flow is that minus ``p``.

    Args:
        motion: (angle in rad, dx, dy in pixels) per image; angle > 0 turns columns towards rows.
        size: (H, W) of the field.

    Shapes:
        motion [*, 3] -> flow [*, 2, H, W] (channel 0 = column, 1 = row, pixels, as the flow labels)

    Examples:
        >>> rigid_flow_field(torch.tensor([0.0, 2.0, -1.0]), (2, 3))[:, 0, 0].tolist()
        [2.0, -1.0]
    """
    h, w = size
    rows = torch.arange(h, device=motion.device, dtype=motion.dtype) - (h - 1) / 2
    cols = torch.arange(w, device=motion.device, dtype=motion.dtype) - (w - 1) / 2
    y, x = rows[:, None].expand(h, w), cols[None, :].expand(h, w)
    angle, dx, dy = (motion[..., i, None, None] for i in range(3))
    cos, sin = angle.cos(), angle.sin()
    flow_x = cos * x - sin * y + dx - x
    flow_y = sin * x + cos * y + dy - y
    return torch.stack([flow_x, flow_y], dim=-3)


def fit_rigid_motion(flow: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """The rigid motion (angle, dx, dy) of :func:`rigid_flow_field` closest to ``flow`` where ``weight`` is set.

    Weighted least squares of the small-angle motion, ``flow ~ (dx - angle * y, dy + angle * x)`` with
    (x, y) relative to the image centre; exact for pure translations, and for the angles of one frame of
    driving (a few hundredths of a radian) within ``angle**2 / 2`` of the field's own rotation.

    Shapes:
        flow [N, 2, H, W], weight [N, H, W] (bool or float) -> [N, 3]

    Examples:
        >>> field = rigid_flow_field(torch.tensor([[0.0, 1.5, -2.0]]), (8, 8))
        >>> fit_rigid_motion(field, torch.ones(1, 8, 8)).round(decimals=4).tolist()
        [[0.0, 1.5, -2.0]]
    """
    h, w = flow.shape[-2:]
    rows = torch.arange(h, device=flow.device, dtype=flow.dtype) - (h - 1) / 2
    cols = torch.arange(w, device=flow.device, dtype=flow.dtype) - (w - 1) / 2
    y, x = rows[:, None].expand(h, w), cols[None, :].expand(h, w)
    weight = weight.to(flow.dtype)
    total = lambda v: (weight * v).sum((-2, -1))  # noqa: E731 - one sum per image
    n, sx, sy, sr = total(torch.ones_like(x)), total(x), total(y), total(x * x + y * y)
    fx, fy = flow[:, 0], flow[:, 1]
    normal = torch.stack([torch.stack([sr, -sy, sx], -1), torch.stack([-sy, n, torch.zeros_like(n)], -1),
                          torch.stack([sx, torch.zeros_like(n), n], -1)], -2)  # [N, 3, 3]
    rhs = torch.stack([total(x * fy - y * fx), total(fx), total(fy)], -1)
    return torch.linalg.solve(normal, rhs)


class RigidFlowHead(nn.Module):
    """From a future feature g to the rigid flow of the static scene in that frame.

    Global average pooling and one linear layer, zero-initialised (no motion at the start of training).

    Args:
        in_channels: C_d.
        output_size: (H, W) of the flow field.

    Shapes:
        g [*, C_d, h, w] -> flow [*, 2, H, W]
    """

    def __init__(self, in_channels: int, *, output_size: tuple[int, int]) -> None:
        super().__init__()
        self.output_size = tuple(output_size)
        self.motion = nn.Linear(in_channels, 3)
        nn.init.zeros_(self.motion.weight)
        nn.init.zeros_(self.motion.bias)

    def forward(self, g: torch.Tensor) -> torch.Tensor:
        flat, lead = flatten_batch(g, 3)
        motion = self.motion(flat.mean(dim=(-2, -1)))
        return unflatten_batch(rigid_flow_field(motion, self.output_size), lead)
