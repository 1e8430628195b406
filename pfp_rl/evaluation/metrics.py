"""Evaluation metrics of the paper's section 4.2 as pure tensor functions.

- perception: :func:`iou` (segmentation), :func:`silog` (depth), :func:`epe` (flow), and their
  unified improvement over a baseline, :func:`m_perception`;
- diversity of sampled futures: :func:`diversity_distance` (DDM) with the distances of
  ``DDM_DISTANCES``;
- the same per image of a batch in one call (NaN for an image without valid pixels), what the
  evaluation uses: :func:`silog_per_image`, :func:`epe_per_image`,
  :func:`segmentation_distance_per_image`, and :func:`diversity_distance` with them;
- control: :func:`balanced_control_mae`;
- uncertainty: :func:`differential_entropy` of the present distribution and :func:`auroc`, to
  check that entropy flags unusual scenes.

Examples:
    >>> import torch
    >>> per_class, mean_iou = iou(torch.tensor([[[0, 1]]]), torch.tensor([[[0, 0]]]), num_classes=2)
    >>> per_class, mean_iou
    (tensor([0.5000, 0.0000]), tensor(0.2500))
"""
from __future__ import annotations

import math
from typing import Callable

import torch
from torch import Tensor

__all__ = [
    "iou",
    "silog",
    "epe",
    "m_perception",
    "segmentation_distance",
    "diversity_distance",
    "DDM_DISTANCES",
    "silog_per_image",
    "epe_per_image",
    "segmentation_distance_per_image",
    "PER_IMAGE_DISTANCES",
    "balanced_control_mae",
    "differential_entropy",
    "auroc",
]

PERCEPTION_TASKS = ("segmentation", "depth", "flow")


def _valid_or_all(valid: Tensor | None, like: Tensor) -> Tensor:
    return torch.ones_like(like, dtype=torch.bool) if valid is None else valid.bool().expand_as(like)


def iou(
    pred_labels: Tensor, target: Tensor, num_classes: int, *, valid: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """Intersection-over-union per class and its mean, accumulated over the whole batch.

    Intersections and unions are summed over all images and pixels before dividing (the standard
    dataset-level IoU, not a mean of per-image IoUs). A class absent from both prediction and
    target has no IoU (NaN) and is left out of the mean.

    Args:
        pred_labels: predicted class per pixel (e.g. ``logits.argmax(-3)``).
        target: true class per pixel.
        num_classes: K; labels must lie in [0, K) wherever ``valid``.
        valid: pixels that count; all if None.

    Shapes:
        pred_labels, target [N, H, W] int, valid [N, H, W] bool -> (per_class [K], mean_iou [])
    """
    if pred_labels.shape != target.shape:
        raise ValueError(f"pred_labels {tuple(pred_labels.shape)} and target {tuple(target.shape)} must have one shape.")
    mask = _valid_or_all(valid, target)
    pred, true = pred_labels[mask].long(), target[mask].long()
    for name, labels in (("pred_labels", pred), ("target", true)):
        if labels.numel() and (labels.min() < 0 or labels.max() >= num_classes):
            raise ValueError(
                f"{name} holds classes {int(labels.min())}..{int(labels.max())} at valid pixels; expected "
                f"[0, {num_classes - 1}]. Mask unlabelled pixels with valid=..., or raise num_classes."
            )
    confusion = torch.bincount(true * num_classes + pred, minlength=num_classes**2).view(num_classes, num_classes)
    intersection = confusion.diagonal().double()
    union = confusion.sum(0).double() + confusion.sum(1).double() - intersection
    per_class = (intersection / union).float()  # 0 / 0 = NaN for absent classes
    return per_class, per_class.nanmean()


def silog(pred: Tensor, target: Tensor, valid: Tensor | None = None) -> Tensor:
    """Scale-invariant logarithmic error (Eigen et al. 2014), pooled over all valid pixels.

    ``sqrt(mean(R^2) - mean(R)^2)`` with ``R = log pred - log target``: the standard deviation of
    the log ratio, in log units (the KITTI benchmark reports 100 x this value). It is computed once
    over every valid pixel of the input, so a whole predicted sequence shares one scale.

    Args:
        pred, target: depths, > 0 wherever ``valid``.
        valid: pixels that count; all if None.

    Shapes:
        pred, target [*] float (e.g. [N, 1, H, W]), valid [*] bool -> []
    """
    mask = _valid_or_all(valid, target)
    if not mask.any():
        raise ValueError(f"silog got no valid pixels (valid mask of shape {tuple(mask.shape)} is all False).")
    r = torch.log(pred[mask]) - torch.log(target[mask])
    return (r.square().mean() - r.mean().square()).clamp_min(0).sqrt()


def epe(pred: Tensor, target: Tensor, valid: Tensor | None = None) -> Tensor:
    """Average end-point error: mean Euclidean distance between flow vectors over valid pixels.

    Shapes:
        pred, target [N, 2, H, W] float, valid [N, 1, H, W] bool -> []
    """
    error = torch.linalg.vector_norm(pred - target, dim=-3)
    mask = _valid_or_all(None if valid is None else valid.squeeze(-3), error)
    if not mask.any():
        raise ValueError(f"epe got no valid pixels (valid mask of shape {tuple(mask.shape)} is all False).")
    return error[mask].mean()


def m_perception(model: dict[str, float], baseline: dict[str, float]) -> float:
    """Unified perception metric: mean improvement over a baseline, in percent.

    ``1/3 (segmentation % increase + depth % decrease + flow % decrease)``, e.g. a segmentation
    term of ``100 (iou - iou_base) / iou_base``. The paper's baseline is *Repeat frame*.

    Args:
        model, baseline: ``{"segmentation": mean IoU, "depth": SILog, "flow": EPE}``.
    """
    for name, scores in (("model", model), ("baseline", baseline)):
        if set(scores) != set(PERCEPTION_TASKS):
            raise ValueError(f"{name} must have exactly the keys {PERCEPTION_TASKS}, got {sorted(scores)}.")
    if min(baseline.values()) <= 0:
        raise ValueError(f"baseline scores must be > 0 to compute a relative change, got {baseline}.")
    seg = (model["segmentation"] - baseline["segmentation"]) / baseline["segmentation"]
    depth = (baseline["depth"] - model["depth"]) / baseline["depth"]
    flow = (baseline["flow"] - model["flow"]) / baseline["flow"]
    return float(100 * (seg + depth + flow) / 3)


def segmentation_distance(a: Tensor, b: Tensor, valid: Tensor | None = None) -> Tensor:
    """``1 - mean IoU`` between two label maps, the paper's segmentation distance for DDM.

    The number of classes is taken from the labels: classes absent from both are left out of the
    mean IoU anyway, so any larger ``num_classes`` gives the same value.

    Shapes:
        a, b [N, H, W] int, valid [N, H, W] bool -> []
    """
    mask = _valid_or_all(valid, b)
    num_classes = int(max(a[mask].max(), b[mask].max())) + 1 if mask.any() else 1
    return 1 - iou(a, b, num_classes, valid=valid)[1]


DDM_DISTANCES: dict[str, Callable[[Tensor, Tensor, Tensor | None], Tensor]] = {
    "segmentation": segmentation_distance,
    "depth": silog,
    "flow": epe,
}
"""The paper's distance d of each task: 1 - IoU, SILog, EPE, called as ``d(a, b, valid)``."""


def _masked_mean(values: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """Mean of each row of ``values`` [N, P] over ``mask`` [N, P], and the row counts (0 -> NaN mean)."""
    n = mask.sum(1)
    total = torch.where(mask, values, torch.zeros((), dtype=values.dtype, device=values.device)).sum(1)
    return total / n, n


def silog_per_image(pred: Tensor, target: Tensor, valid: Tensor) -> Tensor:
    """:func:`silog` of every image of a batch at once; NaN for an image without valid pixels.

    Shapes:
        pred, target [N, *] float, valid broadcastable to target -> [N]
    """
    mask = valid.bool().expand_as(target).flatten(1)
    one = torch.ones((), dtype=pred.dtype, device=pred.device)
    r = torch.log(torch.where(mask, pred.flatten(1), one)) - torch.log(torch.where(mask, target.flatten(1), one))
    mean, n = _masked_mean(r, mask)
    square, _ = _masked_mean(r.square(), mask)
    return torch.where(n > 0, (square - mean.square()).clamp_min(0).sqrt(), float("nan"))


def epe_per_image(pred: Tensor, target: Tensor, valid: Tensor) -> Tensor:
    """:func:`epe` of every image of a batch at once; NaN for an image without valid pixels.

    Shapes:
        pred, target [N, 2, H, W] float, valid [N, 1, H, W] bool -> [N]
    """
    error = torch.linalg.vector_norm(pred - target, dim=-3).flatten(1)
    mean, n = _masked_mean(error, valid.bool().squeeze(-3).expand(*pred.shape[:-3], *pred.shape[-2:]).flatten(1))
    return torch.where(n > 0, mean, float("nan"))


def segmentation_distance_per_image(a: Tensor, b: Tensor, valid: Tensor | None = None) -> Tensor:
    """:func:`segmentation_distance` (1 - mean IoU) of every pair of images at once; NaN without valid pixels.

    One ``bincount`` builds the N confusion matrices (image index, class of ``b``, class of ``a``).

    Shapes:
        a, b [N, H, W] int, valid [N, H, W] bool -> [N]
    """
    mask = _valid_or_all(valid, b).flatten(1)
    a, b = a.flatten(1).long(), b.flatten(1).long()
    num_classes = 1
    if mask.any():
        if min(a[mask].min(), b[mask].min()) < 0:
            raise ValueError("segmentation_distance_per_image got negative class labels at valid pixels; mask them "
                             "with valid=....")
        num_classes = int(max(a[mask].max(), b[mask].max())) + 1
    n_img, k = a.shape[0], num_classes
    image = torch.arange(n_img, device=a.device)[:, None].expand_as(a)
    index = ((image * k + b) * k + a)[mask]
    confusion = torch.bincount(index, minlength=n_img * k * k).view(n_img, k, k).double()
    intersection = confusion.diagonal(dim1=-2, dim2=-1)
    union = confusion.sum(-1) + confusion.sum(-2) - intersection
    return (1 - (intersection / union).nanmean(-1)).float()  # all classes absent -> NaN


PER_IMAGE_DISTANCES: dict[str, Callable[[Tensor, Tensor, Tensor], Tensor]] = {
    "segmentation": segmentation_distance_per_image,
    "depth": silog_per_image,
    "flow": epe_per_image,
}
""":data:`DDM_DISTANCES` of every image of a batch at once: ``d(a [N, *], b [N, *], valid) -> [N]``,
NaN for an image without valid pixels."""


def diversity_distance(
    samples: Tensor,
    target: Tensor,
    distance: Callable[[Tensor, Tensor, Tensor | None], Tensor],
    *,
    valid: Tensor | None = None,
) -> Tensor:
    """Diversity distance metric, ``DDM(Y, P) = min_s d(Y, S_s) - E[d(S, S')]`` (lower is better).

    The expectation over independent samples is estimated by the mean over all ``M (M - 1)``
    ordered pairs of distinct samples ``s != s'`` (pairs of a sample with itself would add zeros and
    bias it down). ``valid`` restricts both terms to the same pixels.

    Args:
        samples: M >= 2 predicted futures, e.g. label maps from M latents of the present distribution.
        target: the observed future Y.
        distance: ``d(a, b, valid) -> []``, e.g. ``DDM_DISTANCES["depth"]``; or a per-image
            ``d(a, b, valid) -> [N]`` of :data:`PER_IMAGE_DISTANCES`, which gives one DDM per image
            (NaN for an image without valid pixels).
        valid: pixels of the target that count, passed to ``distance``.

    Shapes:
        samples [M, *], target [*], valid broadcastable to the target -> [] (per-image d: [N])
    """
    m = samples.shape[0]
    if m < 2 or samples.shape[1:] != target.shape:
        raise ValueError(
            f"samples must be [M >= 2, *target.shape] = [M, {', '.join(map(str, target.shape))}], got "
            f"{tuple(samples.shape)}. Draw at least two futures."
        )
    accuracy = torch.stack([distance(target, samples[s], valid) for s in range(m)]).min(0).values
    spread = torch.stack([distance(samples[s], samples[r], valid) for s in range(m) for r in range(m) if s != r])
    return accuracy - spread.mean(0)


def balanced_control_mae(
    pred: Tensor, target: Tensor, steering: Tensor, *, bins: int = 10,
    steering_range: tuple[float, float] | None = None,
) -> Tensor:
    """Mean absolute error balanced by steering: averaged within each steering bin, then across bins.

    Bins are equal-width over ``steering_range`` (default: the min and max of ``steering``); values
    outside fall into the end bins and empty bins are skipped. Equal-width, not equal-count: with
    equal-count bins every bin weighs the same number of samples and the result would be the plain
    MAE, while equal-width bins give rare sharp turns the weight of straight driving.

    Args:
        pred, target: predicted and true control (speed or steering).
        steering: the expert's steering of each sample, which decides its bin.
        bins: number of bins.
        steering_range: (low, high) edges of the histogram; fix it to compare data sets.

    Shapes:
        pred, target, steering [N] -> []
    """
    if not pred.shape == target.shape == steering.shape or pred.ndim != 1 or pred.numel() == 0:
        raise ValueError(
            f"pred, target and steering must be non-empty [N], got {tuple(pred.shape)}, {tuple(target.shape)}, "
            f"{tuple(steering.shape)}. Flatten them (e.g. x.reshape(-1)) first."
        )
    if bins < 1:
        raise ValueError(f"bins must be >= 1, got {bins}.")
    low, high = steering_range if steering_range is not None else (float(steering.min()), float(steering.max()))
    if high < low:
        raise ValueError(f"steering_range must be (low, high) with low <= high, got {steering_range}.")
    inner_edges = torch.linspace(low, high, bins + 1, dtype=steering.dtype, device=steering.device)[1:-1]
    index = torch.bucketize(steering, inner_edges, right=True)
    error = (pred - target).abs()
    totals = torch.zeros(bins, dtype=error.dtype, device=error.device).index_add_(0, index, error)
    counts = torch.bincount(index, minlength=bins)
    occupied = counts > 0
    return (totals[occupied] / counts[occupied]).mean()


def differential_entropy(scale: Tensor) -> Tensor:
    """Differential entropy of a diagonal Gaussian: ``0.5 L (1 + log 2 pi) + sum log sigma``, in nats.

    Shapes:
        scale [*, L] -> [*]
    """
    return 0.5 * scale.shape[-1] * (1 + math.log(2 * math.pi)) + scale.log().sum(-1)


def auroc(scores: Tensor, labels: Tensor) -> float:
    """Area under the ROC curve: the probability that a positive scores above a negative.

    Rank-based (Mann-Whitney U): ``(sum of positives' ranks - P (P + 1) / 2) / (P Q)`` for P
    positives and Q negatives; tied scores share their average rank, so a tie counts one half.

    Shapes:
        scores [N] float, labels [N] bool or {0, 1} -> float
    """
    if scores.shape != labels.shape or scores.ndim != 1:
        raise ValueError(f"scores and labels must both be [N], got {tuple(scores.shape)} and {tuple(labels.shape)}.")
    positive = labels.bool()
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        raise ValueError(f"auroc needs positives and negatives, got {n_pos} positives and {n_neg} negatives.")
    _, group, counts = torch.unique(scores.double(), return_inverse=True, return_counts=True)
    last_rank = counts.cumsum(0).double()  # 1-based rank of each group's last member
    average_rank = last_rank - (counts.double() - 1) / 2
    rank_sum = average_rank[group][positive].sum()
    return float((rank_sum - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))
