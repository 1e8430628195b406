"""Baselines that predict the future from labels alone, with no learning: the rows beside the model.

- :func:`repeat_frame`, the paper's baseline: the present frame's labels for every future frame.
- :func:`constant_motion`: the present frame pushed along the flow observed between the last two
  past frames (the present frame's flow, t-1 -> t), the same motion assumed at every future step.
  An ego-centred scene scrolls, so this is far stronger than Repeat frame at short horizons.
- :func:`warp_true_flow`: the same warp along the *true future* flows (the flow labels of frames
  t+1 .. t+N_f). It uses future labels: an oracle, the upper bound of any model that predicts flow
  and warps the present with it, not a baseline a model could be compared with fairly.

The warp (:func:`warp_present`) tracks every present pixel: ``p_0`` is its own position, and step k
moves it by the step's displacement field sampled at the pixel nearest to where it is,
``p_k = p_{k-1} + D_k(round(p_{k-1}))`` (positions stay real-valued; sampling is nearest-neighbour).
Its label, depth and flow are splatted to ``round(p_k)``.
A frame's flow label, as sampled (:func:`pfp_rl.data.sampling.flows_into_frames`), is the displacement
that leads to it from the frame before, so step k's field is the flow label of frame t+k. Where several pixels land on one, a moving
class (vehicle, ego, obstacle) wins over a static one, and among equals the later pixel in row-major
order wins, so the result is deterministic. Pixels where no present pixel lands keep the present
frame's values (the background a moving car uncovers is unknown; the present frame is the best
guess there). A pixel whose sampled displacement is invalid stays put for that step; a pixel that
leaves the image is dropped. The ego sits at a fixed pixel of the ego-centred view, so its flow label
is 0 and it stays where it is.

Depth is the present depth with invalid pixels filled by the image's median valid depth (as in
:func:`repeat_frame`), carried with its pixel; flow is the present frame's flow label, carried with
its pixel. Each function takes a batch of sequences ``[B]`` with ``[B, S, ...]`` entries and returns
``{"segmentation": [B, N_f, H, W], "depth": [B, N_f, 1, H, W], "flow": [B, N_f, 2, H, W]}``.

Examples:
    >>> import torch
    >>> seg = torch.zeros(1, 1, 5, dtype=torch.long); seg[0, 0, 2] = 3  # a vehicle at column 2
    >>> step = torch.zeros(1, 2, 2, 1, 5); step[:, :, 0] = 1.0  # one pixel to the right per step
    >>> out = warp_present(seg, torch.ones(1, 1, 1, 5), torch.zeros(1, 2, 1, 5), step)
    >>> out["segmentation"][0, :, 0]
    tensor([[0, 0, 0, 3, 0],
            [0, 0, 0, 0, 3]])
"""
from __future__ import annotations

from typing import Callable, Sequence

import torch
from tensordict import TensorDictBase

from pfp_rl import keys

__all__ = [
    "repeat_frame",
    "constant_motion",
    "warp_true_flow",
    "warp_present",
    "BASELINES",
    "BASELINE_LABELS",
    "MOVING_CLASSES",
]

MOVING_CLASSES: tuple[int, ...] = (3, 4, 5)
"""Class ids that win a collision of the warp: vehicle, ego, obstacle of ``pfp_rl.envs.bev.CLASSES``
(spelled out here so that this module does not import highway-env; a test checks they agree)."""


def _present_depth(batch: TensorDictBase, t: int) -> torch.Tensor:
    """The present depth [B, 1, H, W], invalid pixels filled with the image's median valid depth.

    The metrics take the log of every pixel that is valid in the *future* label, so every predicted
    depth must be > 0. nanmedian is torch.median (the lower middle value) over the valid pixels; an
    image without any valid pixel gets 1 m.
    """
    depth = batch.get(keys.DEPTH)[:, t]
    valid = batch.get(keys.DEPTH_VALID)[:, t].bool()
    fill = torch.where(valid, depth, float("nan")).flatten(1).nanmedian(1).values.nan_to_num(1.0)
    return torch.where(valid, depth, fill[:, None, None, None]).clamp_min(1e-3)


def repeat_frame(batch: TensorDictBase, *, present_index: int, future_frames: int) -> dict[str, torch.Tensor]:
    """The Repeat-frame baseline: the present frame's labels as the prediction of every future frame.

    Depth pixels without a valid present label get the image's median valid depth.

    Shapes:
        batch entries [B, S, ...] -> segmentation [B, N_f, H, W], depth [B, N_f, 1, H, W], flow [B, N_f, 2, H, W]
    """
    t = present_index
    rep = lambda x: x.unsqueeze(1).expand(x.shape[0], future_frames, *x.shape[1:])  # noqa: E731
    return {"segmentation": rep(batch.get(keys.SEGMENTATION)[:, t]), "depth": rep(_present_depth(batch, t)),
            "flow": rep(batch.get(keys.FLOW)[:, t])}


def warp_present(
    segmentation: torch.Tensor,
    depth: torch.Tensor,
    flow: torch.Tensor,
    displacements: torch.Tensor,
    *,
    displacement_valid: torch.Tensor | None = None,
    moving_classes: Sequence[int] = MOVING_CLASSES,
) -> dict[str, torch.Tensor]:
    """Track every present pixel along one displacement field per future step and splat it there.

    Step k moves each pixel by ``displacements[:, k]`` sampled at the pixel nearest to its tracked
    position; the pixel's label, depth and flow are written where it lands (moving classes over
    static ones, then the later pixel in row-major order); pixels nobody lands on keep the present
    values. See the module docstring for invalid displacements and pixels leaving the image.

    Args:
        segmentation, depth, flow: the present frame's labels (depth > 0 everywhere).
        displacements: per future step, the displacement of each pixel (channel 0 = column, 1 = row,
            pixels), in the coordinates of the frame the step starts from.
        displacement_valid: where ``displacements`` holds a value; elsewhere the pixel does not move.
        moving_classes: class ids that win a collision over every other class.

    Shapes:
        segmentation [B, H, W] int, depth [B, 1, H, W], flow [B, 2, H, W], displacements [B, N, 2, H, W],
        displacement_valid [B, N, 1, H, W] bool -> segmentation [B, N, H, W], depth [B, N, 1, H, W],
        flow [B, N, 2, H, W]
    """
    assert segmentation.ndim == 3 and displacements.ndim == 5, (segmentation.shape, displacements.shape)
    b, h, w = segmentation.shape
    n, hw = displacements.shape[1], h * w
    dev = segmentation.device
    rows, cols = torch.meshgrid(torch.arange(h, device=dev), torch.arange(w, device=dev), indexing="ij")
    grid = torch.stack([cols, rows]).to(displacements).view(1, 2, hw)
    position = grid.expand(b, 2, hw).clone()  # [B, 2, HW] real-valued (column, row) of each present pixel
    alive = torch.ones(b, hw, dtype=torch.bool, device=dev)
    moving = torch.isin(segmentation, torch.tensor(list(moving_classes), device=dev))
    source = torch.arange(hw, device=dev).expand(b, hw)
    # One integer per pixel that orders collisions: moving first, then row-major index; decoded by % HW.
    rank = moving.view(b, hw).long() * hw + source
    carried = torch.cat([depth, flow], 1).flatten(2)  # [B, 3, HW]
    labels = segmentation.reshape(b, hw)
    valid = (torch.ones_like(displacements[:, :, :1], dtype=torch.bool) if displacement_valid is None
             else displacement_valid.bool())

    def pixel_of(pos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Nearest pixel (row-major index, clamped into the image) and whether it lies inside."""
        col, row = pos.round().long().unbind(1)
        inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        return row.clamp(0, h - 1) * w + col.clamp(0, w - 1), inside

    out_seg, out_carried = [], []
    for k in range(n):
        here, _ = pixel_of(position)
        step = displacements[:, k].flatten(2).gather(2, here[:, None].expand(b, 2, hw))
        step_valid = valid[:, k].flatten(2).gather(2, here[:, None])
        position = position + torch.where(step_valid, step, 0.0)
        target, inside = pixel_of(position)
        alive = alive & inside
        bucket = torch.where(alive, target, hw)  # the dropped pixels land in one extra bucket
        winner = torch.full((b, hw + 1), -1, dtype=torch.long, device=dev).scatter_reduce(
            1, bucket, torch.where(alive, rank, -1), reduce="amax", include_self=True)[:, :hw]
        landed = winner >= 0
        src = winner.clamp_min(0) % hw
        out_seg.append(torch.where(landed, labels.gather(1, src), labels))
        out_carried.append(torch.where(landed[:, None], carried.gather(2, src[:, None].expand(b, 3, hw)), carried))
    seg = torch.stack(out_seg, 1).view(b, n, h, w)
    values = torch.stack(out_carried, 1).view(b, n, 3, h, w)
    return {"segmentation": seg, "depth": values[:, :, :1], "flow": values[:, :, 1:]}


def _warp(batch: TensorDictBase, t: int, flow_frames: slice | list[int]) -> dict[str, torch.Tensor]:
    return warp_present(batch.get(keys.SEGMENTATION)[:, t], _present_depth(batch, t), batch.get(keys.FLOW)[:, t],
                        batch.get(keys.FLOW)[:, flow_frames],
                        displacement_valid=batch.get(keys.FLOW_VALID)[:, flow_frames])


def constant_motion(batch: TensorDictBase, *, present_index: int, future_frames: int) -> dict[str, torch.Tensor]:
    """The constant-motion baseline: the present frame warped along the last observed flow, repeated.

    The present frame's flow label (the displacement from frame t-1 to t) is the motion of the last
    two past frames; every future step applies it again (see the module docstring for the warp).

    Shapes:
        batch entries [B, S, ...] -> segmentation [B, N_f, H, W], depth [B, N_f, 1, H, W], flow [B, N_f, 2, H, W]
    """
    if present_index < 1:
        raise ValueError(f"constant_motion needs a past frame before the present one (its flow t-1 -> t), got "
                         f"present_index={present_index}; use a config with at least 2 past frames.")
    return _warp(batch.cpu(), present_index, [present_index] * future_frames)


def warp_true_flow(batch: TensorDictBase, *, present_index: int, future_frames: int) -> dict[str, torch.Tensor]:
    """Oracle, uses future labels: the present frame warped along the true flows of frames t+1 .. t+N_f.

    Step k applies the flow label of frame t+k (the displacement from frame t+k-1 to t+k): the best any warp of
    the present frame can do, an upper bound for models that predict flow, not a fair baseline.

    Shapes:
        batch entries [B, S, ...] -> segmentation [B, N_f, H, W], depth [B, N_f, 1, H, W], flow [B, N_f, 2, H, W]
    """
    return _warp(batch.cpu(), present_index, slice(present_index + 1, present_index + 1 + future_frames))


BASELINES: dict[str, Callable[..., dict[str, torch.Tensor]]] = {
    "repeat_frame": repeat_frame,
    "constant_motion": constant_motion,
    "warp_true_flow": warp_true_flow,
}
"""Every baseline by its method name in the evaluation report, in table order."""

BASELINE_LABELS: dict[str, str] = {
    "repeat_frame": "Repeat frame",
    "constant_motion": "Constant motion (last observed flow)",
    "warp_true_flow": "Warp along true future flows (oracle, uses future labels)",
}
