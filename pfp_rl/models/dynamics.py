"""Dynamics model Y (section 3.2, appendix A.2): stacked temporal layers with 2D residual convolutions between.

Examples:
    >>> import torch
    >>> dynamics = Dynamics(16, (12, 16), residual_convs=1)
    >>> dynamics(torch.randn(2, 5, 16, 8, 8)).shape  # [B, S, C, h, w]
    torch.Size([2, 5, 16, 8, 8])
"""
from __future__ import annotations

import torch
from torch import nn

from pfp_rl.models.layers import ResidualBlock2d, flatten_batch, to_channels_last, unflatten_batch
from pfp_rl.models.temporal import Kernel, make_temporal_layer

__all__ = ["Dynamics"]


class Dynamics(nn.Module):
    """Spatio-temporal encoder: features ``x`` of S frames -> dynamics features ``z`` of S frames.

    Layer i maps ``channels[i - 1]`` (the first: ``in_channels``) to ``channels[i]`` channels; between
    two consecutive temporal layers, ``residual_convs`` 2D residual blocks run on each frame. Paper:
    four Temporal Blocks with kernel (2, 3, 3), ``channels=(80, 88, 96, 104)`` and four residual
    convolutions in between. Every temporal layer is causal, so ``z[s]`` depends on ``x[:s + 1]`` only;
    the present ``z_t`` of eq. 1 is the output at the present frame.

    Args:
        in_channels: C of the perception features.
        channels: output channels of each temporal layer; the last one is :attr:`out_channels`.
        model: temporal layer, one of ``pfp_rl.config.TEMPORAL_MODELS``.
        kernel: (k_t, k_s, k_s) of the temporal layers.
        residual_convs: 2D residual blocks between consecutive temporal layers.
        horizontal_motion, vertical_motion, global_context: Temporal Block ablation flags (appendix
            A.3), e.g. ``**pfp_rl.config.TEMPORAL_BLOCK_ABLATIONS["iv"]``.

    Shapes:
        x: [*, S, in_channels, h, w] with any leading batch dims, including none
        returns z: [*, S, channels[-1], h, w]

    Examples:
        >>> import torch
        >>> dynamics = Dynamics(8, (8, 12), model="convgru", residual_convs=0)
        >>> dynamics(torch.randn(5, 8, 6, 6)).shape  # no batch dims
        torch.Size([5, 12, 6, 6])
        >>> dynamics(torch.randn(3, 2, 5, 8, 6, 6)).shape  # two batch dims
        torch.Size([3, 2, 5, 12, 6, 6])
    """

    def __init__(self, in_channels: int, channels: tuple[int, ...], *, model: str = "temporal_block",
                 kernel: Kernel = (2, 3, 3), residual_convs: int = 4, horizontal_motion: bool = True,
                 vertical_motion: bool = True, global_context: bool = True) -> None:
        super().__init__()
        if len(channels) == 0:
            raise ValueError(f"Dynamics needs at least one temporal layer, got channels={channels!r}.")
        self.in_channels = in_channels
        self.channels = tuple(channels)
        inputs = (in_channels, *channels[:-1])
        self.temporal = nn.ModuleList(
            make_temporal_layer(model, c_in, c_out, kernel=kernel, horizontal_motion=horizontal_motion,
                                vertical_motion=vertical_motion, global_context=global_context)
            for c_in, c_out in zip(inputs, channels)
        )
        # One stack per gap between temporal layers: none after the last one.
        self.spatial = nn.ModuleList(
            nn.Sequential(*(ResidualBlock2d(c) for _ in range(residual_convs))) for c in channels[:-1]
        )

    @property
    def out_channels(self) -> int:
        """C_d: channels of the dynamics features z."""
        return self.channels[-1]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim < 4 or x.shape[-3] != self.in_channels:
            raise ValueError(
                f"Dynamics expects features of shape [*, S, C={self.in_channels}, h, w], got {tuple(x.shape)}; "
                f"check that in_channels matches the perception encoder's output channels."
            )
        x, lead = flatten_batch(x, 4)  # [N, S, C, h, w]
        # Channels stored fastest: the 2D convs see channels_last and the temporal layers (after the
        # transpose) channels_last_3d, which oneDNN runs faster on CPU (docs/PERFORMANCE.md).
        x = to_channels_last(x)
        n, s = x.shape[:2]
        for i, layer in enumerate(self.temporal):
            if i > 0:
                frames = self.spatial[i - 1](x.flatten(0, 1))
                x = frames.unflatten(0, (n, s))
            x = layer(x.transpose(1, 2)).transpose(1, 2)  # temporal layers take time in dim 2
        return unflatten_batch(x.contiguous(), lead)
