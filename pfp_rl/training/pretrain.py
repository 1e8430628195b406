"""Perception pre-training on single frames (paper section 4.1), then the semantic branch is frozen.

The paper pre-trains its scene-understanding encoder on image datasets to predict segmentation and
depth, then uses it frozen. Here the semantic branch of :class:`~pfp_rl.models.perception.
PerceptionEncoder` learns the same two tasks on the individual frames of our expert sequences, with
:class:`~pfp_rl.models.perception.SingleFrameHeads`, the top-k cross-entropy and the scale-invariant
depth loss of the full model. The heads are thrown away (the paper), or, for a model with a present
path (``decoder.present_path``), they are the model's own ``"present_heads"`` and are frozen with it.
:func:`single_frame_iou` measures the result on held-out frames.
"""
from __future__ import annotations

import copy
from typing import Callable

import torch
from tensordict import TensorDictBase

from pfp_rl import keys
from pfp_rl.config.pfp_config import PFPConfig
from pfp_rl.evaluation.metrics import epe_per_image, iou
from pfp_rl.models.perception import SingleFrameHeads
from pfp_rl.models.pfp_model import PFPModel
from pfp_rl.objectives.terms import huber_flow_loss, scale_invariant_depth_loss, top_k_cross_entropy

__all__ = ["pretrain_perception", "single_frame_iou", "observed_flow_epe"]


def _new_heads(model: PFPModel, stage: int, device) -> SingleFrameHeads:
    config = model.config
    return SingleFrameHeads(
        model.parts["perception"].features_channels(stage), num_classes=config.data.num_classes,
        channels=tuple(config.decoder.channels), output_size=tuple(config.data.image_size),
    ).to(device)


def _heads(model: PFPModel, device) -> list[tuple[SingleFrameHeads, int]]:
    """The heads to pre-train, each with the semantic stage it reads (-1: the branch's output).

    The paper's model gets throw-away heads on the branch's output. A model with a present path trains
    its own ``present_heads``; if they read an earlier stage, throw-away heads on the output train the
    rest of the branch too. The first pair is the one :func:`single_frame_iou` reports.
    """
    if "present_heads" not in model.parts:
        return [(_new_heads(model, -1, device), -1)]
    stage = model.config.decoder.present_stage
    own = [(model.parts["present_heads"], stage)]
    return own if stage < 0 else own + [(_new_heads(model, -1, device), -1)]


@torch.no_grad()
def single_frame_iou(model: PFPModel, heads: SingleFrameHeads, batches: list[TensorDictBase], *,
                     stage: int = -1, device: torch.device | str = "cpu") -> tuple[torch.Tensor, torch.Tensor]:
    """Per-class IoU and mIoU of the single-frame segmentation on every frame of ``batches``.

    ``heads`` read the semantic features of ``stage`` (see :meth:`PerceptionEncoder.encode_frames`).

    Pooled over all frames (as Table 1's mIoU); classes absent from both prediction and labels are NaN.

    Returns:
        (per-class IoU [K], mIoU over the classes present)
    """
    encoder, k = model.parts["perception"], model.io.data.num_classes
    was_training = (encoder.training, heads.training)
    encoder.eval()
    heads.eval()
    predicted, labels = [], []
    for batch in batches:
        frames = batch.get(keys.PIXELS).flatten(0, 1).to(device)
        predicted.append(heads(encoder.encode_frames(frames, stage=stage))[0].argmax(-3).cpu())
        labels.append(batch.get(keys.SEGMENTATION).flatten(0, 1))
    encoder.train(was_training[0])
    heads.train(was_training[1])
    target = torch.cat(labels)
    return iou(torch.cat(predicted), target.clamp_min(0), k, valid=target >= 0)


@torch.no_grad()
def observed_flow_epe(model: PFPModel, batches: list[TensorDictBase], *, device: torch.device | str = "cpu") -> float:
    """Mean end-point error (px) of the flow estimator on every consecutive frame pair of ``batches``,
    against the flow label of the second frame of each pair (the displacement between them)."""
    estimator = model.parts["present_flow"]
    was_training = estimator.training
    estimator.eval()
    errors = []
    for batch in batches:
        pixels = batch.get(keys.PIXELS).to(device)
        flow = estimator(pixels[:, :-1].flatten(0, 1), pixels[:, 1:].flatten(0, 1))
        errors.append(epe_per_image(flow.cpu(), batch.get(keys.FLOW)[:, 1:].flatten(0, 1),
                                    batch.get(keys.FLOW_VALID)[:, 1:].flatten(0, 1)))
    estimator.train(was_training)
    return float(torch.cat(errors).nanmean())


def _observed_flow_loss(model: PFPModel, batch: TensorDictBase, device, *, pairs: int = 2) -> torch.Tensor:
    """Huber loss of the flow estimator on ``pairs`` random frame pairs (f-1, f) of each sequence, against
    the flow label of frame f (the displacement from f-1 to f): what the frames show, no future needed. The
    estimator is small, so more pairs per step cost little and steady its training."""
    config, pixels = model.config, batch.get(keys.PIXELS)
    b, s = pixels.shape[:2]
    f = 1 + torch.rand(b, s - 1).argsort(-1)[:, : min(pairs, s - 1)]  # distinct pairs per sequence
    rows = torch.arange(b)[:, None]

    def at(key, frames):
        return batch.get(key)[rows, frames].flatten(0, 1).to(device)

    flow = model.parts["present_flow"](at(keys.PIXELS, f - 1), at(keys.PIXELS, f))
    return huber_flow_loss(flow, at(keys.FLOW, f), at(keys.FLOW_VALID, f),
                           delta=config.loss.flow_huber_delta).mean()


def pretrain_perception(
    model: PFPModel,
    sample: Callable[[], TensorDictBase],
    *,
    steps: int,
    lr: float = 3e-4,
    grad_clip: float = 5.0,
    device: torch.device | str = "cpu",
    callback: Callable[[int, dict[str, float]], None] | None = None,
    freeze: bool = True,
    frames_per_sequence: int = 2,
    eval_batches: list[TensorDictBase] | None = None,
    eval_every: int = 0,
    keep_best: bool = False,
) -> dict[str, float]:
    """Train the perception encoder's semantic branch on single frames, then freeze it.

    With ``decoder.present_flow`` the flow estimator also learns the flow of frame pairs
    (:func:`_observed_flow_loss`), and is frozen with it.

    Args:
        model: the full model; only ``model.parts["perception"].semantic`` is trained.
        sample: returns a batch ``[B]`` with ``"pixels"`` [B, S, 3, H, W] and the segmentation and
            depth labels [B, S, ...]; every frame is used as an independent image.
        steps: optimisation steps (Adam).
        callback: called as ``callback(step, losses)`` after each step (progress, logging).
        freeze: freeze the branch (and the model's present heads) at the end
            (:meth:`PFPModel.freeze_perception`).
        frames_per_sequence: random frames taken from each sampled sequence (consecutive frames
            are nearly identical, so more would cost time and add little).
        eval_batches, eval_every: every ``eval_every`` steps (and after the last), the held-out
            :func:`single_frame_iou` on ``eval_batches`` is added to the callback's losses as
            ``pretrain_miou`` (the pre-training curve), and with a present-flow head its
            :func:`observed_flow_epe` as ``pretrain_flow_epe``.
        keep_best: with ``eval_batches``, end with the trained parts as they were at the evaluation of the highest
            ``pretrain_miou`` (the first of equals), not as the last step left them.

    Returns:
        The last step's losses, ``{"pretrain_segmentation": ..., "pretrain_depth": ...}`` (summed over
        the heads, see :func:`_heads`; and ``pretrain_miou`` of the first, with ``eval_batches``); with
        ``keep_best``, also ``pretrain_kept_step`` and ``pretrain_kept_miou``, the evaluation it ended with.
    """
    config: PFPConfig = model.config
    encoder = model.parts["perception"]
    heads = _heads(model, device)
    flow_head = model.parts.get("present_flow")
    trained = [encoder.semantic, *(h for h, _ in heads), *([flow_head] if flow_head is not None else [])]
    params = [p for part in trained for p in part.parameters()]
    optimizer = torch.optim.Adam(params, lr=lr)
    encoder.train()
    for part in trained[1:]:  # the heads and the flow head; the encoder's train() covered its semantic branch
        part.train()
    best: tuple[float, int, list[dict[str, torch.Tensor]]] | None = None  # (mIoU, step, the trained parts' states)
    losses: dict[str, float] = {}
    for step in range(1, steps + 1):
        batch = sample()
        b, s = batch.get(keys.PIXELS).shape[:2]
        pick = torch.rand(b, s).argsort(-1)[:, : min(frames_per_sequence, s)]  # distinct frames per row
        rows = torch.arange(b)[:, None]

        def frames_of(key):
            return batch.get(key)[rows, pick].flatten(0, 1).to(device)

        frames, segmentation = frames_of(keys.PIXELS), frames_of(keys.SEGMENTATION)
        depth, depth_valid = frames_of(keys.DEPTH), frames_of(keys.DEPTH_VALID)
        seg_loss = depth_loss = 0.0
        for h, stage in heads:
            logits, pred_depth = h(encoder.encode_frames(frames, stage=stage))
            seg_loss = seg_loss + top_k_cross_entropy(logits, segmentation, k_ratio=config.loss.top_k_ratio).mean()
            depth_loss = depth_loss + scale_invariant_depth_loss(pred_depth, depth, depth_valid).mean()
        total = seg_loss + depth_loss
        flow_loss = _observed_flow_loss(model, batch, device) if flow_head is not None else None
        if flow_loss is not None:
            total = total + flow_loss
        if not torch.isfinite(total):
            raise FloatingPointError(
                f"Perception pre-training loss became {float(total)} at step {step} (segmentation "
                f"{float(seg_loss)}, depth {float(depth_loss)}); lower the learning rate or check the labels."
            )
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(params, grad_clip)
        optimizer.step()
        losses = {"pretrain_segmentation": seg_loss.item(), "pretrain_depth": depth_loss.item()}
        if flow_loss is not None:
            losses["pretrain_flow"] = flow_loss.item()
        if eval_batches and (step == steps or (eval_every and step % eval_every == 0)):
            own, stage = heads[0]
            losses["pretrain_miou"] = float(single_frame_iou(model, own, eval_batches, stage=stage, device=device)[1])
            if flow_head is not None:
                losses["pretrain_flow_epe"] = observed_flow_epe(model, eval_batches, device=device)
            if keep_best and (best is None or losses["pretrain_miou"] > best[0]):
                best = (losses["pretrain_miou"], step, [copy.deepcopy(part.state_dict()) for part in trained])
        if callback is not None:
            callback(step, losses)
    if best is not None:
        for part, state in zip(trained, best[2]):
            part.load_state_dict(state)
        losses = {**losses, "pretrain_kept_step": float(best[1]), "pretrain_kept_miou": best[0]}
    if freeze:
        model.freeze_perception()
    return losses
