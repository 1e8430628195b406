"""Backward warping: moving maps along a flow read at the target pixel."""
from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["backward_warp"]


def backward_warp(image: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """``out[p] = image[p - flow[p]]``, bilinear, edge pixels repeated outside the image.

    Moves the content of ``image`` by ``flow`` pixels when the flow is uniform; the flow is read at
    the target pixel (the usual backward-warping approximation of a forward flow).

    Args:
        image: maps to move.
        flow: displacement in pixels, channel 0 = column (x), channel 1 = row (y), as the flow labels.

    Shapes:
        image [*, C, H, W], flow [*, 2, H, W] -> [*, C, H, W]

    Examples:
        >>> image = torch.zeros(1, 1, 4, 4); image[..., 1, 1] = 1.0
        >>> flow = torch.zeros(1, 2, 4, 4); flow[:, 0] = 2.0  # two pixels to the right
        >>> backward_warp(image, flow)[0, 0, 1].tolist()
        [0.0, 0.0, 0.0, 1.0]
    """
    if flow.shape[-3] != 2 or flow.shape[-2:] != image.shape[-2:] or flow.shape[:-3] != image.shape[:-3]:
        raise ValueError(f"backward_warp needs image [*, C, H, W] and flow [*, 2, H, W] of the same * and (H, W); "
                         f"got image {tuple(image.shape)} and flow {tuple(flow.shape)}.")
    lead = image.shape[:-3]
    x, f = image.reshape(-1, *image.shape[-3:]), flow.reshape(-1, *flow.shape[-3:])
    h, w = x.shape[-2:]
    rows = torch.arange(h, device=x.device, dtype=f.dtype)[:, None].expand(h, w)
    cols = torch.arange(w, device=x.device, dtype=f.dtype)[None, :].expand(h, w)
    # pixel centres in grid_sample's [-1, 1] coordinates (align_corners=False)
    gx = (cols - f[:, 0] + 0.5) * (2.0 / w) - 1.0
    gy = (rows - f[:, 1] + 0.5) * (2.0 / h) - 1.0
    out = F.grid_sample(x, torch.stack([gx, gy], -1).to(x.dtype), mode="bilinear", padding_mode="border",
                        align_corners=False)
    return out.reshape(*lead, *out.shape[-3:])
