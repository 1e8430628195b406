"""Perception encoder E_perception (section 3.1, appendix A.1).

The paper concatenates a pre-trained scene-understanding encoder (segmentation + depth) with the
features of a pre-trained PWC-Net. We have neither, so:

* the *semantic* branch is a small residual CNN that can be pre-trained on single frames with
  :class:`SingleFrameHeads` (segmentation + depth, as the paper's teacher) and then frozen with
  :meth:`PerceptionEncoder.freeze_semantic`;
* the optional *motion* branch sees each frame concatenated with the previous one (the first frame
  with itself, so it stays causal) and stands in for PWC-Net's features; it is trained with the rest.
"""
from __future__ import annotations

import torch
from torch import nn

from pfp_rl.models.decoders import Decoder, PositiveDepth
from pfp_rl.models.layers import ConvBnReLU, Freezable, ResidualBlock2d, flatten_batch, unflatten_batch


def _strided_stages(in_channels: int, stage_channels: tuple[int, ...], blocks_per_stage: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    previous = in_channels
    for channels in stage_channels:
        layers.append(ConvBnReLU(previous, channels, stride=2))
        layers.extend(ResidualBlock2d(channels) for _ in range(blocks_per_stage))
        previous = channels
    return nn.Sequential(*layers)


class PerceptionEncoder(nn.Module):
    """Per-frame CNN from images to perception features x_t.

    Args:
        in_channels: image channels (3).
        stage_channels: channels of each stride-2 stage; features are at 1 / 2**len(stage_channels).
        blocks_per_stage: residual blocks after each strided convolution.
        out_channels: C, channels of the output features (semantic + motion).
        motion: add the motion branch on consecutive frame pairs.
        motion_channels: channels of the motion branch inside ``out_channels``.

    Shapes:
        pixels: [*, S, 3, H, W], uint8 in [0, 255] or float in [0, 1] -> [*, S, C, H / d, W / d]
        with d = 2 ** len(stage_channels).

    Examples:
        >>> enc = PerceptionEncoder(stage_channels=(8, 16), out_channels=16, motion_channels=4)
        >>> enc(torch.zeros(2, 5, 3, 32, 32, dtype=torch.uint8)).shape
        torch.Size([2, 5, 16, 8, 8])
    """

    def __init__(
        self,
        *,
        in_channels: int = 3,
        stage_channels: tuple[int, ...],
        blocks_per_stage: int = 1,
        out_channels: int,
        motion: bool = True,
        motion_channels: int = 16,
    ) -> None:
        super().__init__()
        if motion and motion_channels >= out_channels:
            raise ValueError(
                f"motion_channels ({motion_channels}) must be smaller than out_channels ({out_channels}): "
                "the motion features are part of the output channels."
            )
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.stage_channels, self.blocks_per_stage = tuple(stage_channels), blocks_per_stage
        self.downsample = 2 ** len(stage_channels)
        semantic_channels = out_channels - motion_channels if motion else out_channels
        self.semantic = nn.Sequential(
            _strided_stages(in_channels, stage_channels, blocks_per_stage),
            ConvBnReLU(stage_channels[-1], semantic_channels, kernel_size=1),
        )
        self.semantic_channels = semantic_channels
        self.motion = None
        if motion:
            self.motion = nn.Sequential(
                _strided_stages(2 * in_channels, tuple(motion_channels for _ in stage_channels), 0),
                ConvBnReLU(motion_channels, motion_channels, kernel_size=1),
            )

    def _check(self, pixels: torch.Tensor) -> None:
        if pixels.ndim < 4 or pixels.shape[-3] != self.in_channels:
            raise ValueError(
                f"PerceptionEncoder expects images of shape [*, S, {self.in_channels}, H, W], got "
                f"{tuple(pixels.shape)}. Pass a sequence of frames with channels first (uint8 or float in [0, 1])."
            )
        h, w = pixels.shape[-2:]
        if h % self.downsample or w % self.downsample:
            raise ValueError(
                f"Image size {h}x{w} is not divisible by the encoder's downsampling {self.downsample}; "
                "resize the images or change perception.stage_channels."
            )
        if pixels.is_floating_point() and not torch.isfinite(pixels).all():
            raise ValueError("The input images contain NaN or infinite values; check the data pipeline.")

    @staticmethod
    def normalise(pixels: torch.Tensor) -> torch.Tensor:
        """uint8 [0, 255] -> float [0, 1]; float input is taken as already in [0, 1]."""
        if pixels.dtype == torch.uint8:
            return pixels.float().div_(255.0)
        return pixels.float()

    def encode_frames(self, images: torch.Tensor, *, stage: int = -1) -> torch.Tensor:
        """Semantic features of independent frames: [N, 3, H, W] -> [N, C_sem, h, w].

        With ``stage=k >= 0``, the output of the k-th stride-2 stage of the semantic branch instead:
        [N, stage_channels[k], H / 2**(k+1), W / 2**(k+1)] (finer features for the present heads).
        """
        x = self.normalise(images)
        if stage < 0:
            return self.semantic(x)
        return self.semantic[0][: (stage + 1) * (1 + self.blocks_per_stage)](x)

    def features_channels(self, stage: int = -1) -> int:
        """Channels of :meth:`encode_frames`'s output at ``stage``."""
        return self.semantic_channels if stage < 0 else self.stage_channels[stage]

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        self._check(pixels)
        frames, lead = flatten_batch(self.normalise(pixels), 4)  # [N, S, 3, H, W]
        n, s = frames.shape[:2]
        features = self.semantic(frames.flatten(0, 1))
        if self.motion is not None:
            previous = torch.cat([frames[:, :1], frames[:, :-1]], dim=1)
            pairs = torch.cat([previous, frames], dim=2).flatten(0, 1)
            features = torch.cat([features, self.motion(pairs)], dim=1)
        return unflatten_batch(features.unflatten(0, (n, s)), lead)

    def freeze_semantic(self) -> None:
        """Freeze the (pre-trained) semantic branch, as the paper freezes its perception encoders.

        The branch's BatchNorm layers are put in eval mode and stay there through ``train()``.
        """
        for p in self.semantic.parameters():
            p.requires_grad_(False)
        self._semantic_frozen = True
        self.semantic.eval()

    @property
    def semantic_frozen(self) -> bool:
        """Whether :meth:`freeze_semantic` was called."""
        return getattr(self, "_semantic_frozen", False)

    def train(self, mode: bool = True) -> PerceptionEncoder:
        super().train(mode)
        if getattr(self, "_semantic_frozen", False):
            self.semantic.eval()
        return self


class SingleFrameHeads(Freezable, nn.Module):
    """Single-frame segmentation and depth decoders for pre-training the semantic branch.

    Thrown away after pre-training in the paper's model; kept, frozen, as the present frame's
    prediction by :class:`~pfp_rl.models.present_path.PresentAnchoredDecoders`.

    Shapes:
        features: [N, C_sem, h, w] -> (segmentation logits [N, K, H, W], depth [N, 1, H, W] > 0)
    """

    def __init__(
        self, in_channels: int, *, num_classes: int, channels: tuple[int, int, int], output_size: tuple[int, int]
    ) -> None:
        super().__init__()
        self.segmentation = Decoder(in_channels, num_classes, channels=channels, output_size=output_size)
        self.depth = nn.Sequential(Decoder(in_channels, 1, channels=channels, output_size=output_size), PositiveDepth())

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.segmentation(features), self.depth(features)
