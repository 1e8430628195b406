"""The depth label's own ray cast, run on predicted class probabilities (``decoder.present_depth="rays"``).

Our depth label is a function of the segmentation (:func:`pfp_rl.envs.labels.free_space_depth`): along each
bearing from the ego, the range of the first blocking pixel. Given each pixel's probability of blocking,
independent across pixels, the first hit along a bearing lies at its j-th pixel (in order of range) with
probability ``P_j = p_j * prod_{i<j} (1 - p_i)``, and past every pixel (at the view's border) with the rest.
:class:`RayCastDepth` returns the expected log-range of the first hit, ``sum_j P_j log r_j + P_none log
border``: the log-depth that minimises the expected squared log error under those probabilities (the
depth loss and SILog compare log-depths). With probabilities of 0 and 1 it is the label's cast exactly;
where the segmentation is unsure it is smooth, as a regression head's depth is, rather than cut by one
stray pixel.

Examples:
    >>> import torch
    >>> cast = RayCastDepth((8, 8), metres_per_pixel=1.0, blocking=(0,))
    >>> probs = torch.zeros(1, 2, 8, 8); probs[:, 1] = 1.0  # class 1 everywhere: nothing blocks
    >>> bool(torch.allclose(cast(probs).exp().flatten(), torch.as_tensor(cast.rays.border[cast.rays.bins]).float()))
    True
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from pfp_rl.envs.labels import ViewRays, view_rays

__all__ = ["RayCastDepth"]


class RayCastDepth(nn.Module):
    """Expected log-range of the first blocking pixel along each pixel's bearing.

    Args:
        image_size: (H, W) of the view.
        metres_per_pixel: its scale (the ranges' unit; SILog ignores it).
        blocking: the classes that stop a ray (off-road, vehicle, obstacle); those not below K are ignored.

    Holds no weights: the rays' geometry is in buffers (not saved in the state dict).

    Shapes:
        probs [*, K, H, W] (class probabilities) -> log-depth [*, 1, H, W]
    """

    def __init__(self, image_size: tuple[int, int], metres_per_pixel: float, blocking: tuple[int, ...]) -> None:
        super().__init__()
        self.image_size, self.blocking = tuple(image_size), tuple(blocking)
        self.rays: ViewRays = view_rays(self.image_size, metres_per_pixel)
        n = len(self.rays.range_m)
        members = [np.flatnonzero(self.rays.bins == b) for b in range(self.rays.n_bins)]
        members = [m[np.argsort(self.rays.range_m[m], kind="stable")] for m in members]
        order = np.full((self.rays.n_bins, max(len(m) for m in members)), n)  # n: a pad that never blocks
        for b, m in enumerate(members):
            order[b, : len(m)] = m
        log_range = np.log(np.maximum(np.append(self.rays.range_m, 1.0), 1e-6))
        self.register_buffer("order", torch.as_tensor(order), persistent=False)
        self.register_buffer("log_range", torch.as_tensor(log_range, dtype=torch.float32), persistent=False)
        self.register_buffer("log_border", torch.as_tensor(np.log(np.maximum(self.rays.border, 1e-6)), dtype=torch.float32),
                             persistent=False)
        self.register_buffer("bins", torch.as_tensor(self.rays.bins), persistent=False)

    def forward(self, probs: torch.Tensor) -> torch.Tensor:
        if probs.shape[-2:] != self.image_size:
            raise ValueError(f"RayCastDepth was built for views of {self.image_size} pixels; got probabilities "
                             f"{tuple(probs.shape)} ([*, K, H, W]).")
        lead, k = probs.shape[:-3], probs.shape[-3]
        classes = [c for c in self.blocking if c < k]
        p = probs[..., classes, :, :].sum(-3).reshape(-1, len(self.bins)).clamp(0.0, 1.0)
        p = torch.cat([p, p.new_zeros(p.shape[0], 1)], dim=-1)[:, self.order]  # [N, bins, L] in order of range
        survive = torch.cumprod(1.0 - p, dim=-1)
        before = torch.cat([torch.ones_like(survive[..., :1]), survive[..., :-1]], dim=-1)
        expected = (p * before * self.log_range[self.order]).sum(-1) + survive[..., -1] * self.log_border
        return expected[:, self.bins].reshape(*lead, 1, *self.image_size)
