"""Decoders from spatial features to dense outputs (appendix A.2).

Each decoder is two upsampling convolutions (x2 bilinear then 3x3 conv, c=32), a 3x3 conv (c=16),
a final 1x1 conv without activation and a bilinear interpolation to the image resolution. All
future frames are decoded in one call: leading dims are folded into the batch.

Speed (docs/PERFORMANCE.md): the convolutions run in channels-last memory format, which oneDNN
runs faster on CPU for these narrow layers, and :class:`FutureDecoders` upsamples its input once
for its three heads instead of once per head. Outputs are returned contiguous, as before.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from pfp_rl.models.layers import ConvBnReLU, flatten_batch, to_channels_last, unflatten_batch


def _upsample2(x: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)


class Decoder(nn.Module):
    """One dense head.

    Args:
        in_channels: channels of the input features.
        out_channels: channels of the output map.
        channels: (c_up1, c_up2, c_conv) (paper: 32, 32, 16).
        output_size: (H, W) of the output.

    Shapes:
        [*, in_channels, h, w] -> [*, out_channels, H, W]
    """

    def __init__(
        self, in_channels: int, out_channels: int, *, channels: tuple[int, int, int], output_size: tuple[int, int]
    ) -> None:
        super().__init__()
        c1, c2, c3 = channels
        self.output_size = tuple(output_size)
        self.up1 = ConvBnReLU(in_channels, c1)
        self.up2 = ConvBnReLU(c1, c2)
        self.conv = ConvBnReLU(c2, c3)
        self.head = nn.Conv2d(c3, out_channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x, lead = flatten_batch(x, 3)
        return unflatten_batch(self.decode_upsampled(_upsample2(to_channels_last(x))), lead)

    def decode_upsampled(self, x: torch.Tensor) -> torch.Tensor:
        """The layers after the first x2 upsampling: [N, in, 2h, 2w] -> [N, out, H, W] (contiguous)."""
        x = self.up2(_upsample2(self.up1(x)))
        x = self.head(self.conv(x))
        x = F.interpolate(x, size=self.output_size, mode="bilinear", align_corners=False)
        return x.contiguous()


class PositiveDepth(nn.Module):
    """Depth in metres, kept strictly positive (the scale-invariant loss takes its log)."""

    def __init__(self, min_depth: float = 1e-2) -> None:
        super().__init__()
        self.min_depth = min_depth

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.softplus(x) + self.min_depth


class FutureDecoders(nn.Module):
    """The segmentation, depth and flow decoders D_s, D_d, D_f of section 3.3.

    Args:
        in_channels: C_d, channels of the future features g.
        num_classes: K segmentation classes.
        channels: decoder widths, see :class:`Decoder`.
        output_size: (H, W) of the image.

    Shapes:
        g: [*, C_d, h, w] -> (segmentation logits [*, K, H, W], depth [*, 1, H, W] > 0,
        flow [*, 2, H, W] in pixels)
    """

    def __init__(
        self, in_channels: int, *, num_classes: int, channels: tuple[int, int, int], output_size: tuple[int, int]
    ) -> None:
        super().__init__()
        self.segmentation = Decoder(in_channels, num_classes, channels=channels, output_size=output_size)
        self.depth = nn.Sequential(
            Decoder(in_channels, 1, channels=channels, output_size=output_size), PositiveDepth()
        )
        self.flow = Decoder(in_channels, 2, channels=channels, output_size=output_size)

    HEADS: tuple[str, ...] = ("segmentation", "depth", "flow")

    def forward(self, g: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.decode(g, self.HEADS)

    def decode(self, g: torch.Tensor, heads: tuple[str, ...], *, positive_depth: bool = True) -> tuple[torch.Tensor, ...]:
        """Only the named heads (a subset of :attr:`HEADS`, in that order), sharing one upsampling.

        ``positive_depth=False`` returns the depth head's raw output, before :class:`PositiveDepth`
        (a log-depth correction for :class:`~pfp_rl.models.present_path.PresentAnchoredDecoders`).

        Shapes:
            g: [*, C_d, h, w] -> one [*, C_head, H, W] per name in ``heads``
        """
        unknown = [h for h in heads if h not in self.HEADS]
        if unknown:
            raise ValueError(f"Unknown decoder heads {unknown}; expected some of {self.HEADS}.")
        x, lead = flatten_batch(g, 3)
        x = _upsample2(to_channels_last(x))  # shared by the heads
        outputs = []
        for name in heads:
            if name == "depth":
                y = self.depth[0].decode_upsampled(x)
                y = self.depth[1](y) if positive_depth else y
            else:
                y = getattr(self, name).decode_upsampled(x)
            outputs.append(unflatten_batch(y, lead))
        return tuple(outputs)
