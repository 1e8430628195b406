"""A small optical-flow network on two frames: our stand-in for the paper's pre-trained PWC-Net (issue 11).

The paper's perception includes PWC-Net (Sun et al. 2018), a flow network pre-trained and then frozen.
:class:`FlowEstimator` keeps its key idea at the size of our images: features of both frames, a local
cost volume (the correlation of the present frame's features with the previous frame's, shifted by every
displacement within ``max_displacement``), and convolutions that turn the matching costs into flow. It
estimates the flow of the previous frame (its displacement to the present one) at half resolution and
upsamples it. Most of a bird's-eye view is texture-less (grass, asphalt), where matching says nothing;
there the flow is the ego's own rigid motion, so the estimator regresses that motion from the pooled
features (three numbers, :func:`~pfp_rl.models.rigid_flow.rigid_flow_field`) and adds a local residual
where things move on their own. Pre-trained with the perception on the flow labels of frame pairs
(:func:`pfp_rl.training.pretrain.pretrain_perception`), it gives
:class:`~pfp_rl.models.present_path.PresentAnchoredDecoders` the motion it observed.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from pfp_rl.models.layers import ConvBnReLU, Freezable, ResidualBlock2d
from pfp_rl.models.rigid_flow import rigid_flow_field

__all__ = ["FlowEstimator", "cost_volume"]


def cost_volume(present: torch.Tensor, previous: torch.Tensor, max_displacement: int) -> torch.Tensor:
    """Correlation of ``present`` with ``previous`` shifted by every (dy, dx) in [-r, r]^2 (zero outside).

    Channel ``(dy + r) * (2r + 1) + (dx + r)`` at pixel p is ``mean_c present[c, p] * previous[c, p + (dy, dx)]``:
    high where the previous frame's content at p + (dy, dx) looks like the present one's at p.

    Shapes:
        present, previous [N, C, h, w] -> [N, (2r + 1)**2, h, w]
    """
    r = max_displacement
    h, w = present.shape[-2:]
    padded = F.pad(previous, (r, r, r, r))
    costs = [(present * padded[..., dy : dy + h, dx : dx + w]).mean(1)
             for dy in range(2 * r + 1) for dx in range(2 * r + 1)]
    return torch.stack(costs, 1)


class FlowEstimator(Freezable, nn.Module):
    """Flow from frame t-1 to frame t, estimated from the two frames.

    Args:
        channels: width of the frame features and of the flow convolutions.
        max_displacement: r, the cost volume's reach at half resolution (2r pixels of the image).

    Shapes:
        previous, current [N, 3, H, W] (uint8 or float in [0, 1]) -> flow [N, 2, H, W] in pixels
        (channel 0 = column, 1 = row), the displacement of each pixel of ``previous`` to ``current``

    Pre-trained with the perception, then frozen (:meth:`freeze`), as the paper freezes PWC-Net.

    Examples:
        >>> net = FlowEstimator(channels=8, max_displacement=2)
        >>> net(torch.zeros(2, 3, 16, 16), torch.zeros(2, 3, 16, 16)).shape
        torch.Size([2, 2, 16, 16])
    """

    def __init__(self, *, channels: int = 24, max_displacement: int = 3) -> None:
        super().__init__()
        self.max_displacement = max_displacement
        self.features = nn.Sequential(ConvBnReLU(3, channels, stride=2), ResidualBlock2d(channels))
        costs = (2 * max_displacement + 1) ** 2
        self.body = nn.Sequential(ConvBnReLU(costs + channels, channels), ResidualBlock2d(channels),
                                  ResidualBlock2d(channels))
        self.residual = nn.Conv2d(channels, 2, 3, padding=1)
        self.ego_motion = nn.Linear(channels, 3)

    @staticmethod
    def _normalise(images: torch.Tensor) -> torch.Tensor:
        return images.float().div(255.0) if images.dtype == torch.uint8 else images.float()

    def forward(self, previous: torch.Tensor, current: torch.Tensor) -> torch.Tensor:
        size = current.shape[-2:]
        f_prev, f_cur = self.features(self._normalise(previous)), self.features(self._normalise(current))
        # The flow of `previous` points from each of its pixels into `current`: correlate from its side.
        x = self.body(torch.cat([cost_volume(f_prev, f_cur, self.max_displacement), f_prev], 1))
        scale = size[-1] / x.shape[-1]  # half-resolution pixels -> image pixels
        local = F.interpolate(self.residual(x), size=size, mode="bilinear", align_corners=False) * scale
        return rigid_flow_field(self.ego_motion(x.mean(dim=(-2, -1))), tuple(size)) + local
