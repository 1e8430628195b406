"""Small convolutional building blocks shared by the parts of the network.

All layers use batch normalisation and ReLU, as the paper's appendix A.2 states.
"""
from __future__ import annotations

import torch
from torch import nn


class ConvBnReLU(nn.Sequential):
    """``Conv2d -> BatchNorm2d -> ReLU``.

    Shapes:
        [N, in_channels, H, W] -> [N, out_channels, H / stride, W / stride]
    """

    def __init__(self, in_channels: int, out_channels: int, *, kernel_size: int = 3, stride: int = 1) -> None:
        super().__init__(
            nn.Conv2d(in_channels, out_channels, kernel_size, stride=stride, padding=kernel_size // 2, bias=False),
            nn.BatchNorm2d(out_channels),
            nn.ReLU(inplace=True),
        )


class ResidualBlock2d(nn.Module):
    """Bottleneck residual 2D convolution (He et al. 2016): 1x1 -> 3x3 -> 1x1 with a skip.

    The 3x3 convolution works on ``out_channels // 2`` channels. The paper's parameter budget
    (0.8M for dynamics + distributions with twelve residual convolutions at ~100 channels) only
    fits low-rank blocks like these; full 3x3 residual pairs would need ~2M.
    With ``stride=2`` or a change of channels the skip path is a strided 1x1 convolution.

    Shapes:
        [N, in_channels, H, W] -> [N, out_channels, H / stride, W / stride]
    """

    def __init__(self, in_channels: int, out_channels: int | None = None, *, stride: int = 1) -> None:
        super().__init__()
        out_channels = out_channels or in_channels
        mid = max(out_channels // 2, 1)
        self.body = nn.Sequential(
            ConvBnReLU(in_channels, mid, kernel_size=1),
            ConvBnReLU(mid, mid, stride=stride),
            nn.Conv2d(mid, out_channels, 1, bias=False),
            nn.BatchNorm2d(out_channels),
        )
        self.skip: nn.Module = nn.Identity()
        if stride != 1 or in_channels != out_channels:
            self.skip = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False), nn.BatchNorm2d(out_channels)
            )
        self.act = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.body(x) + self.skip(x))


def to_channels_last(x: torch.Tensor) -> torch.Tensor:
    """The same values with the channel dim (-3) stored fastest: channels-last for [N, C, H, W].

    oneDNN's CPU convolutions of our narrow layers run faster in this layout (docs/PERFORMANCE.md).
    For [N, S, C, H, W] the layout is such that ``x.transpose(1, 2)`` is ``channels_last_3d``.
    A no-op when ``x`` is already laid out so.
    """
    if x.ndim < 3 or x.stride(-3) == 1:
        return x
    return x.movedim(-3, -1).contiguous().movedim(-1, -3)


def flatten_batch(x: torch.Tensor, feature_dims: int) -> tuple[torch.Tensor, torch.Size]:
    """Merge all leading batch dims of ``x`` into one, keeping the last ``feature_dims``.

    Returns the flattened tensor and the leading shape, for :func:`unflatten_batch`.
    """
    lead = x.shape[: x.ndim - feature_dims]
    return x.reshape(-1, *x.shape[x.ndim - feature_dims:]), lead


def unflatten_batch(x: torch.Tensor, lead: torch.Size) -> torch.Tensor:
    """Inverse of :func:`flatten_batch`."""
    return x.reshape(*lead, *x.shape[1:])


class Freezable:
    """Mixin for a pre-trained ``nn.Module`` that is frozen afterwards (as the paper freezes its encoders).

    :meth:`freeze` stops its parameters training and keeps its BatchNorm layers in eval mode through later
    ``train()`` calls of the model around it.
    """

    def freeze(self) -> None:
        for p in self.parameters():
            p.requires_grad_(False)
        self._frozen = True
        self.eval()

    def train(self, mode: bool = True):
        return super().train(mode and not getattr(self, "_frozen", False))

