"""Temporal models: the paper's Temporal Block (section 3.2, Fig. 3) and the comparison models of Table 1.

Every model has the same interface, so :class:`pfp_rl.models.dynamics.Dynamics` can stack any of them:
``Model(in_channels, out_channels, *, kernel=(k_t, k_s, k_s))`` maps ``[N, C_in, S, H, W]`` to
``[N, C_out, S, H, W]`` (time in dim 2, like ``nn.Conv3d``). All are causal in time: the output at frame
``s`` depends only on input frames ``<= s``. 3D convolutions get ``k_t - 1`` frames of zero padding on
the left in time and none on the right; spatially they use "same" padding. All layers use batch
normalisation and ReLU (appendix A.2), except where a comment says otherwise.

Examples:
    >>> import torch
    >>> layer = make_temporal_layer("temporal_block", 8, 12)
    >>> layer(torch.randn(2, 8, 5, 16, 16)).shape
    torch.Size([2, 12, 5, 16, 16])
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from pfp_rl.config.parts import TEMPORAL_MODELS
from pfp_rl.models.layers import ResidualBlock2d, flatten_batch, unflatten_batch

__all__ = [
    "CausalConv3d",
    "FrameConv3d",
    "TemporalBlock",
    "ResidualConv3d",
    "ConvGRUTemporal",
    "SeparableInception3d",
    "StaticSpatial",
    "make_temporal_layer",
]

Kernel = tuple[int, int, int]
POOL_SIZES: tuple[int, ...] = (1, 2, 4)
"""Spatial output sizes of the Temporal Block's global pools: full, half and quarter size."""


def _check_kernel(kernel: Kernel) -> None:
    if len(kernel) != 3 or not all(isinstance(k, int) and k > 0 for k in kernel):
        raise ValueError(f"kernel must be (k_t, k_h, k_w) of positive ints, got {kernel!r}.")
    if kernel[1] % 2 == 0 or kernel[2] % 2 == 0:
        raise ValueError(f"spatial kernel sizes must be odd for 'same' padding, got kernel={kernel!r}.")


def _hidden(in_channels: int) -> int:
    # The paper compresses the channels before each 3D convolution without saying by how much;
    # we halve them, as its authors' follow-up code (FIERY) does.
    return max(1, in_channels // 2)


class FrameConv3d(nn.Conv3d):
    """An ``nn.Conv3d`` with stride 1 and padding ``(0, k_h // 2, k_w // 2)``, run as one 2D convolution.

    Each output frame is a 2D convolution of its ``k_t`` input frames stacked along the channels, with
    the weight reshaped to match, so the values (and the parameters, and checkpoints) are those of
    the 3D convolution. oneDNN's CPU kernels run our narrow (16-64 channel) 2D convolutions several
    times faster than the same 3D ones, forward and backward (docs/PERFORMANCE.md). With a
    ``channels_last_3d`` input the reshapes are views.

    Shapes:
        [N, C_in, S + k_t - 1, H, W] -> [N, C_out, S, H, W]
    """

    def __init__(self, in_channels: int, out_channels: int, kernel: Kernel, *, bias: bool = False) -> None:
        _check_kernel(kernel)
        super().__init__(in_channels, out_channels, kernel, padding=(0, kernel[1] // 2, kernel[2] // 2), bias=bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        kt, kh, kw = self.kernel_size
        n, c, frames_in, h, w = x.shape
        s = frames_in - kt + 1
        frames = x.transpose(1, 2)  # [N, S + k_t - 1, C, H, W]
        if kt > 1:  # window i of output frame j is input frame j + i: stack the k_t windows on the channels
            frames = torch.cat([frames[:, i:i + s] for i in range(kt)], dim=2)
        weight = self.weight.transpose(1, 2).reshape(self.out_channels, kt * c, kh, kw)
        y = F.conv2d(frames.reshape(n * s, kt * c, h, w), weight, self.bias, padding=self.padding[1:])
        return y.reshape(n, s, self.out_channels, h, w).transpose(1, 2)


class CausalConv3d(nn.Sequential):
    """``Conv3d -> BatchNorm3d [-> ReLU]``, zero padded ``k_t - 1`` frames on the left in time only.

    The convolution is a :class:`FrameConv3d` (an ``nn.Conv3d`` run as a 2D convolution).

    Args:
        in_channels: C_in.
        out_channels: C_out.
        kernel: (k_t, k_h, k_w); the spatial sizes must be odd.
        activation: end with a ReLU (False for the last layer before a residual sum).

    Shapes:
        [N, C_in, S, H, W] -> [N, C_out, S, H, W]
    """

    def __init__(self, in_channels: int, out_channels: int, kernel: Kernel = (2, 3, 3), *,
                 activation: bool = True) -> None:
        _check_kernel(kernel)
        kt = kernel[0]
        layers: list[nn.Module] = [
            nn.ConstantPad3d((0, 0, 0, 0, kt - 1, 0), 0.0) if kt > 1 else nn.Identity(),
            FrameConv3d(in_channels, out_channels, kernel),
            nn.BatchNorm3d(out_channels),
        ]
        if activation:
            layers.append(nn.ReLU(inplace=True))
        super().__init__(*layers)


def _projection(in_channels: int, out_channels: int) -> nn.Module:
    """Skip path of a residual: identity, or a 1x1x1 convolution when the channels change."""
    if in_channels == out_channels:
        return nn.Identity()
    return CausalConv3d(in_channels, out_channels, (1, 1, 1), activation=False)


def _causal_time_mean(x: torch.Tensor, kt: int) -> torch.Tensor:
    """Mean over each frame and its ``kt - 1`` predecessors, ``[N, C, S, H, W] -> same``.

    Frames before the sequence start are left out of the mean rather than counted as zeros, so the
    first frames' context is not dimmed. Shifted sums, not ``avg_pool3d``: the maps are pooled to at
    most 4x4 here, where a pooling kernel costs more in overhead than the additions.
    """
    s = x.shape[2]
    total = x.clone()
    for lag in range(1, min(kt, s)):
        total[:, :, lag:] += x[:, :, :-lag]
    count = torch.arange(1, s + 1, device=x.device, dtype=x.dtype).clamp(max=kt)
    return total / count.view(s, 1, 1)


def _per_frame(fn, x: torch.Tensor) -> torch.Tensor:
    """Apply a 2D op ``fn`` ([N', C, H, W] -> [N', C', H', W']) to every frame of ``[N, C, S, H, W]``.

    On a ``channels_last_3d`` input the frames are a channels-last 2D view, no copy, and 2D pooling
    and interpolation kernels are faster than their 3D versions on these small maps.
    """
    n, c, s, h, w = x.shape
    y = fn(x.transpose(1, 2).reshape(n * s, c, h, w))
    return y.reshape(n, s, *y.shape[1:]).transpose(1, 2)


class _GlobalContext(nn.Module):
    """The Temporal Block's global head: pool at full, half and quarter size, 1x1x1 conv, upsample.

    The paper pools with kernels (k_t, H, W), (k_t, H/2, W/2) and (k_t, H/4, W/4). We pool spatially
    to 1x1, 2x2 and 4x4 outputs with adaptive pooling instead, which is the same operation when H and
    W are divisible by 4 (kernel = stride = H/p x W/p) and still works for any H, W. In time the pool
    is causal: the mean of the current and the k_t - 1 previous frames.

    Shapes:
        [N, C_in, S, H, W] -> [N, len(POOL_SIZES) * C_out, S, H, W]
    """

    def __init__(self, in_channels: int, out_channels: int, kt: int) -> None:
        super().__init__()
        self.kt = kt
        self.convs = nn.ModuleList(CausalConv3d(in_channels, out_channels, (1, 1, 1)) for _ in POOL_SIZES)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s, h, w = x.shape[2:]
        out = []
        for size, conv in zip(POOL_SIZES, self.convs):
            pooled = _causal_time_mean(_per_frame(lambda f: F.adaptive_avg_pool2d(f, size), x), self.kt)
            # The paper's order (Fig. 3): pool -> 1x1x1 conv -> bilinear upsampling to (H, W); the conv
            # runs on the pooled map, which is cheaper. From a 1x1 map, bilinear upsampling is a
            # broadcast: expand instead (same values, no kernel).
            up = conv(pooled)
            if size == 1:
                up = up.expand(-1, -1, s, h, w)
            else:
                up = _per_frame(lambda f: F.interpolate(f, size=(h, w), mode="bilinear", align_corners=False), up)
            out.append(up)
        return torch.cat(out, dim=1)


class TemporalBlock(nn.Module):
    """The paper's Temporal Block (section 3.2, Fig. 3).

    Local head: parallel 3D convolutions (1, k_s, k_s) spatial, (k_t, 1, k_s) horizontal motion,
    (k_t, k_s, 1) vertical motion and (k_t, k_s, k_s) complete motion, each after a 1x1x1 convolution
    compressing the channels to ``in_channels // 2``. Global head (:class:`_GlobalContext`): causal 3D
    average pools at full, half and quarter spatial size, each followed by a 1x1x1 convolution and
    bilinear upsampling. Local and global features are concatenated and fused by a final 1x1x1
    convolution to ``out_channels``, added to the input (1x1x1 projection when the channels differ).

    Args:
        in_channels: C_in.
        out_channels: C_out.
        kernel: (k_t, k_s, k_s) of the 3D convolutions (paper: (2, 3, 3)).
        horizontal_motion: keep the (k_t, 1, k_s) branch.
        vertical_motion: keep the (k_t, k_s, 1) branch.
        global_context: keep the global pooling head. The flags give the ablations of appendix A.3,
            see ``pfp_rl.config.TEMPORAL_BLOCK_ABLATIONS``; (i) keeps only (k_t, k_s, k_s) and (1, k_s, k_s).

    Shapes:
        [N, C_in, S, H, W] -> [N, C_out, S, H, W]

    Examples:
        >>> import torch
        >>> block = TemporalBlock(8, 12, global_context=False)
        >>> block(torch.randn(2, 8, 5, 6, 6)).shape
        torch.Size([2, 12, 5, 6, 6])
    """

    def __init__(self, in_channels: int, out_channels: int, *, kernel: Kernel = (2, 3, 3),
                 horizontal_motion: bool = True, vertical_motion: bool = True,
                 global_context: bool = True) -> None:
        super().__init__()
        _check_kernel(kernel)
        kt, kh, kw = kernel
        hidden = _hidden(in_channels)
        kernels = [(1, kh, kw), (kt, kh, kw)]
        if horizontal_motion:
            kernels.append((kt, 1, kw))
        if vertical_motion:
            kernels.append((kt, kh, 1))
        self.local = nn.ModuleList(
            nn.Sequential(CausalConv3d(in_channels, hidden, (1, 1, 1)), CausalConv3d(hidden, hidden, k))
            for k in kernels
        )
        self.context = _GlobalContext(in_channels, hidden, kt) if global_context else None
        fused = hidden * (len(kernels) + (len(POOL_SIZES) if global_context else 0))
        # No ReLU before the sum: like ResidualBlock2d, the ReLU comes after adding the skip path.
        self.fuse = CausalConv3d(fused, out_channels, (1, 1, 1), activation=False)
        self.skip = _projection(in_channels, out_channels)
        self.act = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        assert x.ndim == 5, x.shape
        features = [branch(x) for branch in self.local]
        if self.context is not None:
            features.append(self.context(x))
        return self.act(self.fuse(torch.cat(features, dim=1)) + self.skip(x))


class ResidualConv3d(nn.Module):
    """3D residual block (Hara et al., 2018): two causal (k_t, k_s, k_s) convolutions and a skip path.

    Each block sees ``2 (k_t - 1) + 1`` frames, as its two convolutions are both temporal.

    Shapes:
        [N, C_in, S, H, W] -> [N, C_out, S, H, W]

    Examples:
        >>> import torch
        >>> ResidualConv3d(8, 12)(torch.randn(2, 8, 5, 6, 6)).shape
        torch.Size([2, 12, 5, 6, 6])
    """

    def __init__(self, in_channels: int, out_channels: int, *, kernel: Kernel = (2, 3, 3)) -> None:
        super().__init__()
        self.body = nn.Sequential(
            CausalConv3d(in_channels, out_channels, kernel),
            CausalConv3d(out_channels, out_channels, kernel, activation=False),
        )
        self.skip = _projection(in_channels, out_channels)
        self.act = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.body(x) + self.skip(x))


class ConvGRUTemporal(nn.Module):
    """Convolutional GRU run causally over time (Ballas et al., 2016); outputs the hidden state of every frame.

    ``h_s = (1 - u) h_{s-1} + u tanh(W x_s + U (r h_{s-1}))`` with update gate ``u`` and reset gate
    ``r``, all k_s x k_s convolutions; ``h_{-1} = 0``. ``k_t`` is unused: the recurrence carries the
    whole past. Departure from "BatchNorm + ReLU everywhere": the gates use sigmoid / tanh, and only
    the input-to-hidden convolution, computed for all frames at once, is batch-normalised, since
    statistics shared across the steps of the recurrence are ill-defined.

    Shapes:
        [N, C_in, S, H, W] -> [N, C_out, S, H, W]

    Examples:
        >>> import torch
        >>> ConvGRUTemporal(8, 12)(torch.randn(2, 8, 5, 6, 6)).shape
        torch.Size([2, 12, 5, 6, 6])
    """

    def __init__(self, in_channels: int, out_channels: int, *, kernel: Kernel = (2, 3, 3)) -> None:
        super().__init__()
        _check_kernel(kernel)
        _, kh, kw = kernel
        padding = (kh // 2, kw // 2)
        self.out_channels = out_channels
        self.input_gates = nn.Sequential(
            nn.Conv2d(in_channels, 3 * out_channels, (kh, kw), padding=padding, bias=False),
            nn.BatchNorm2d(3 * out_channels),
        )
        # No biases: the BatchNorm of the input gates already adds one per gate.
        self.hidden_gates = nn.Conv2d(out_channels, 2 * out_channels, (kh, kw), padding=padding, bias=False)
        self.hidden_candidate = nn.Conv2d(out_channels, out_channels, (kh, kw), padding=padding, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        assert x.ndim == 5, x.shape
        n, _, s, h, w = x.shape
        frames, lead = flatten_batch(x.transpose(1, 2), 3)
        gates = unflatten_batch(self.input_gates(frames), lead)  # [N, S, 3 C_out, H, W]
        state = x.new_zeros(n, self.out_channels, h, w)
        states = []
        for t in range(s):
            x_update, x_reset, x_candidate = gates[:, t].chunk(3, dim=1)
            h_update, h_reset = self.hidden_gates(state).chunk(2, dim=1)
            update = torch.sigmoid(x_update + h_update)
            reset = torch.sigmoid(x_reset + h_reset)
            candidate = torch.tanh(x_candidate + self.hidden_candidate(reset * state))
            state = (1 - update) * state + update * candidate
            states.append(state)
        return torch.stack(states, dim=2)


class SeparableInception3d(nn.Module):
    """Separable 3D Inception block (S3D, Xie et al., 2018), made causal in time.

    Four branches concatenated to ``out_channels`` (split as evenly as possible): a 1x1x1 convolution;
    two branches of 1x1x1 compression -> (1, k_s, k_s) spatial -> (k_t, 1, 1) temporal convolution
    (S3D uses two such 3x3 branches where Inception v1 had 3x3 and 5x5); and a (k_t, k_s, k_s) max
    pool -> 1x1x1 convolution. The pool is causal: frame 0 is replicated on the left, which leaves
    each max over real frames only.

    Shapes:
        [N, C_in, S, H, W] -> [N, C_out, S, H, W]

    Examples:
        >>> import torch
        >>> SeparableInception3d(8, 12)(torch.randn(2, 8, 5, 6, 6)).shape
        torch.Size([2, 12, 5, 6, 6])
    """

    def __init__(self, in_channels: int, out_channels: int, *, kernel: Kernel = (2, 3, 3)) -> None:
        super().__init__()
        _check_kernel(kernel)
        if out_channels < 4:
            raise ValueError(f"SeparableInception3d needs out_channels >= 4 for its 4 branches, got {out_channels}.")
        kt, kh, kw = kernel
        hidden = _hidden(in_channels)
        c0, c1, c2, c3 = (out_channels // 4 + (i < out_channels % 4) for i in range(4))

        def separable(out: int) -> nn.Sequential:
            return nn.Sequential(
                CausalConv3d(in_channels, hidden, (1, 1, 1)),
                CausalConv3d(hidden, out, (1, kh, kw)),
                CausalConv3d(out, out, (kt, 1, 1)),
            )

        self.branches = nn.ModuleList([
            CausalConv3d(in_channels, c0, (1, 1, 1)),
            separable(c1),
            separable(c2),
            nn.Sequential(
                nn.ReplicationPad3d((0, 0, 0, 0, kt - 1, 0)),
                nn.MaxPool3d((kt, kh, kw), stride=1, padding=(0, kh // 2, kw // 2)),
                CausalConv3d(in_channels, c3, (1, 1, 1)),
            ),
        ])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([branch(x) for branch in self.branches], dim=1)


class StaticSpatial(nn.Module):
    """No temporal context (Table 1's "Static"): a 2D residual convolution applied to each frame alone.

    Uses :class:`pfp_rl.models.layers.ResidualBlock2d`, whose 3x3 kernel ignores ``kernel``.

    Shapes:
        [N, C_in, S, H, W] -> [N, C_out, S, H, W]

    Examples:
        >>> import torch
        >>> StaticSpatial(8, 12)(torch.randn(2, 8, 5, 6, 6)).shape
        torch.Size([2, 12, 5, 6, 6])
    """

    def __init__(self, in_channels: int, out_channels: int, *, kernel: Kernel = (2, 3, 3)) -> None:
        super().__init__()
        _check_kernel(kernel)
        self.block = ResidualBlock2d(in_channels, out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        frames, lead = flatten_batch(x.transpose(1, 2), 3)
        return unflatten_batch(self.block(frames), lead).transpose(1, 2)


_MODELS: dict[str, type[nn.Module]] = {
    "temporal_block": TemporalBlock,
    "res3d": ResidualConv3d,
    "convgru": ConvGRUTemporal,
    "s3d": SeparableInception3d,
    "static": StaticSpatial,
}
assert tuple(_MODELS) == TEMPORAL_MODELS, (tuple(_MODELS), TEMPORAL_MODELS)


def make_temporal_layer(model: str, in_channels: int, out_channels: int, *, kernel: Kernel = (2, 3, 3),
                        horizontal_motion: bool = True, vertical_motion: bool = True,
                        global_context: bool = True) -> nn.Module:
    """One temporal layer by name, one of ``pfp_rl.config.TEMPORAL_MODELS``.

    The ablation flags apply to ``"temporal_block"`` only; turning one off for another model is an error.

    Shapes:
        [N, C_in, S, H, W] -> [N, C_out, S, H, W]

    Examples:
        >>> make_temporal_layer("s3d", 8, 12, kernel=(3, 3, 3)).__class__.__name__
        'SeparableInception3d'
    """
    if model not in _MODELS:
        raise ValueError(f"Unknown temporal model {model!r}; expected one of {TEMPORAL_MODELS}.")
    flags = dict(horizontal_motion=horizontal_motion, vertical_motion=vertical_motion,
                 global_context=global_context)
    if model == "temporal_block":
        return TemporalBlock(in_channels, out_channels, kernel=kernel, **flags)
    if not all(flags.values()):
        raise ValueError(
            f"Temporal Block ablation flags {flags} only apply to model 'temporal_block', got model {model!r}; "
            f"use ablation 'v' (all True) with the comparison models."
        )
    return _MODELS[model](in_channels, out_channels, kernel=kernel)
