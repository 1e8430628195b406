"""The per-term losses of the paper's section 3.6 as pure tensor functions.

:mod:`pfp_rl.objectives` wires them to TensorDict keys; here everything is tensor in, tensor out, with
an explicit batch of images ``N`` (flatten batch and time before calling).

Examples:
    >>> import torch
    >>> from pfp_rl.objectives.terms import discounted_sum
    >>> discounted_sum(torch.tensor([1.0, 1.0, 1.0]), gamma=0.5)
    tensor(1.7500)
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.distributions import Independent, Normal, kl_divergence

_MIN_DEPTH = 1e-6  # keeps log() finite if a positive prediction underflows


def top_k_cross_entropy(logits: Tensor, target: Tensor, *, k_ratio: float, ignore_index: int = -1) -> Tensor:
    """Bootstrapped cross-entropy (Wu et al. 2016): per image, the mean CE of its hardest pixels.

    Of the ``n`` labelled pixels of an image (those whose target is not ``ignore_index``) the
    ``k = ceil(k_ratio * n)`` with the largest cross-entropy are kept and averaged. With
    ``k_ratio=1`` this is the plain mean cross-entropy; an image without labelled pixels gives 0.

    Args:
        logits: unnormalised class scores.
        target: class indices, ``ignore_index`` for unlabelled pixels.
        k_ratio: fraction of pixels kept, in (0, 1].
        ignore_index: label of pixels left out.

    Shapes:
        logits [N, K, H, W], target [N, H, W] int64 -> [N]
    """
    if not 0 < k_ratio <= 1:
        raise ValueError(f"k_ratio must be in (0, 1], got {k_ratio}.")
    assert logits.ndim == 4 and target.shape == (logits.shape[0], *logits.shape[2:]), (logits.shape, target.shape)
    ce = F.cross_entropy(logits, target, ignore_index=ignore_index, reduction="none").flatten(1)
    labelled = (target != ignore_index).flatten(1)
    n = labelled.sum(1)
    # float64 so that e.g. 0.1 * 30 does not round up to 4 kept pixels
    k = torch.ceil(n.double() * k_ratio - 1e-9).long()
    # topk of the largest k, not a full sort: 2.5x faster on CPU for 64x64 images (docs/PERFORMANCE.md)
    k_max = int(k.max()) if k.numel() else 0
    hardest = torch.topk(ce.masked_fill(~labelled, float("-inf")), k_max, dim=1).values
    kept = torch.arange(k_max, device=ce.device) < k[:, None]
    return torch.where(kept, hardest, 0.0).sum(1) / k.clamp_min(1)


def scale_invariant_depth_loss(pred: Tensor, target: Tensor, valid: Tensor) -> Tensor:
    """Scale-invariant log depth loss of MegaDepth (Li & Snavely 2018), per image.

    With ``R = log pred - log target`` over the ``n`` valid pixels:
    ``mean(R^2) - mean(R)^2``, the variance of the log ratio. Multiplying ``pred`` by a constant
    shifts every ``R`` equally and leaves the loss unchanged. An image without valid pixels gives 0.

    Args:
        pred: predicted depth, > 0 (clamped at 1e-6 so an underflow cannot give ``-inf``).
        target: ground-truth depth, > 0 where ``valid``; anything elsewhere.
        valid: which pixels count.

    Shapes:
        pred, target [N, 1, H, W] float, valid [N, 1, H, W] bool -> [N]
    """
    assert pred.shape == target.shape == valid.shape and pred.ndim == 4, (pred.shape, target.shape, valid.shape)
    ones = torch.ones_like(pred)
    r = torch.log(torch.where(valid, pred.clamp_min(_MIN_DEPTH), ones)) - torch.log(torch.where(valid, target, ones))
    n = valid.flatten(1).sum(1).clamp_min(1)
    r = r.flatten(1)
    return r.square().sum(1) / n - (r.sum(1) / n).square()


def huber_flow_loss(pred: Tensor, target: Tensor, valid: Tensor, *, delta: float) -> Tensor:
    """Huber loss of optical flow, averaged over the valid pixels and both flow components.

    Per component ``x = pred - target``: ``0.5 x^2`` if ``|x| < delta`` else
    ``delta (|x| - 0.5 delta)``. An image without valid pixels gives 0.

    Shapes:
        pred, target [N, 2, H, W] float, valid [N, 1, H, W] bool -> [N]
    """
    assert pred.shape == target.shape and pred.ndim == 4, (pred.shape, target.shape)
    assert valid.shape == (pred.shape[0], 1, *pred.shape[2:]), (valid.shape, pred.shape)
    mask = valid.expand_as(pred)
    per_element = F.huber_loss(pred, torch.where(mask, target, pred.detach()), reduction="none", delta=delta)
    return (per_element * mask).flatten(1).sum(1) / mask.flatten(1).sum(1).clamp_min(1)


def discounted_sum(per_step: Tensor, gamma: float) -> Tensor:
    """``sum_i gamma^i x_i`` over the last dim, ``i = 0 .. N-1`` (the paper's discounted horizon).

    Shapes:
        per_step [*, N] -> [*]
    """
    weights = gamma ** torch.arange(per_step.shape[-1], device=per_step.device, dtype=per_step.dtype)
    return (per_step * weights).sum(-1)


def extrapolate_control(value: Tensor, rate: Tensor, steps: int) -> Tensor:
    """The control head's linear extrapolation ``value + i * rate`` for ``i < steps`` (``i = 0``: the
    present frame), what the control loss trains and the evaluation scores.

    Shapes:
        value, rate [*, 1] -> [*, steps, 1]

    Examples:
        >>> extrapolate_control(torch.tensor([[5.0]]), torch.tensor([[0.5]]), 3).squeeze(-1)
        tensor([[5.0000, 5.5000, 6.0000]])
    """
    i = torch.arange(steps, device=value.device, dtype=value.dtype)[:, None]
    return value.unsqueeze(-2) + i * rate.unsqueeze(-2)


def control_loss(
    speed_hat: Tensor,
    accel_hat: Tensor,
    steer_hat: Tensor,
    steer_rate_hat: Tensor,
    speed_target: Tensor,
    steer_target: Tensor,
    gamma: float,
    *,
    speed_scale: float = 1.0,
    steering_scale: float = 1.0,
) -> Tensor:
    """The paper's control loss: discounted squared error of a linear extrapolation of the outputs.

    ``L_c = sum_{i<N_c} gamma^i [(v_{t+i} - (v_hat + i vdot_hat))^2 / s_v^2 + (theta_{t+i} - (theta_hat + i thetadot_hat))^2 / s_theta^2]``,
    with ``speed_target[..., i, :] = v_{t+i}`` (``i = 0`` is the present frame), likewise steering.
    The scales ``s_v``, ``s_theta`` (our addition; the paper's loss is ``s = 1``, raw m/s and rad) put
    both errors in the data's units: with the data's standard deviations a prediction of the mean
    costs about 1 per step, whatever the scenario's speeds.

    Shapes:
        speed_hat, accel_hat, steer_hat, steer_rate_hat [*, 1];
        speed_target, steer_target [*, N_c, 1] -> [*]
    """
    n_c = speed_target.shape[-2]
    squared = _squared_control_error(extrapolate_control(speed_hat, accel_hat, n_c),
                                     extrapolate_control(steer_hat, steer_rate_hat, n_c), speed_target, steer_target,
                                     speed_scale=speed_scale, steering_scale=steering_scale)
    return discounted_sum(squared, gamma)


def _squared_control_error(speed_hat: Tensor, steer_hat: Tensor, speed_target: Tensor, steer_target: Tensor, *,
                           speed_scale: float, steering_scale: float) -> Tensor:
    """Per frame, the squared speed and steering errors in the control units, summed: [*, N, 1] (all four) -> [*, N]."""
    speed = ((speed_target - speed_hat) / speed_scale).square()
    return (speed + ((steer_target - steer_hat) / steering_scale).square()).squeeze(-1)


def ego_control_loss(speed_hat: Tensor, steer_hat: Tensor, speed_target: Tensor, steer_target: Tensor, *,
                     speed_scale: float = 1.0, steering_scale: float = 1.0) -> Tensor:
    """The forecast ego controls' loss (``decoder.odometry_controls="predicted"``, our addition): the squared
    error of each future frame's speed and steering in the control units, averaged over the N_f frames,
    ``mean_i [(v_{t+i} - v_hat_i)^2 / s_v^2 + (theta_{t+i} - theta_hat_i)^2 / s_theta^2]``.

    Shapes:
        speed_hat, steer_hat, speed_target, steer_target [*, N_f, 1] -> [*]

    Examples:
        >>> ego_control_loss(torch.tensor([[[1.0], [2.0]]]), torch.zeros(1, 2, 1), torch.tensor([[[2.0], [2.0]]]),
        ...                  torch.tensor([[[0.0], [0.2]]]), speed_scale=2.0, steering_scale=0.2)
        tensor([0.6250])
    """
    return _squared_control_error(speed_hat, steer_hat, speed_target, steer_target, speed_scale=speed_scale,
                                  steering_scale=steering_scale).mean(-1)


def diagonal_gaussian_kl(loc_q: Tensor, scale_q: Tensor, loc_p: Tensor, scale_p: Tensor) -> Tensor:
    """``KL(Q || P)`` of two diagonal Gaussians, summed over the latent dim.

    In the paper Q is the future distribution F and P the present distribution.

    Shapes:
        loc_q, scale_q, loc_p, scale_p [*, L] -> [*]
    """
    return kl_divergence(Independent(Normal(loc_q, scale_q), 1), Independent(Normal(loc_p, scale_p), 1))
