"""Fine-tune a model's control head by conditional imitation, the rest of the model frozen.

The world model and the driving policy share perception and dynamics (section 3.5); with
``config.control.detach_dynamics`` the control loss never reaches them anyway. So the control head
can be trained on its own on more expert data (DAgger's take-overs, :mod:`pfp_rl.policies.dagger`) without
changing a single prediction of the world model: :func:`fit_control_head` updates only
``model.parts["control"]``, with torchrl's :class:`~pfp_rl.objectives.ConditionalImitationLoss` on
:meth:`~pfp_rl.models.PFPModel.control_actor` and windows of T + N_c - 1 frames (all the control
loss reads), balanced by steering and speed as in training (:class:`~pfp_rl.data.sampling.SequenceSampler`).

Examples:
    >>> from pfp_rl.training.checkpoint import load_model   # doctest: +SKIP
    >>> model = load_model("pfp_rl/assets/cpu_policy.pt")   # doctest: +SKIP
    >>> result = fit_control_head(model, ["data/intersection", "data/dagger1"], steps=1000)  # doctest: +SKIP
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from tqdm.auto import tqdm

from pfp_rl import keys
from pfp_rl.data.sampling import SequenceSampler
from pfp_rl.data.sources import Paths, open_datasets
from pfp_rl.models.pfp_model import PFPModel
from pfp_rl.objectives.imitation_loss import ConditionalImitationLoss


@dataclass
class ImitationResult:
    """What :func:`fit_control_head` did: steps, the training loss (mean of the first and last tenth of
    the steps) and the held-out loss before and after (None without held-out data)."""

    steps: int
    train_loss_start: float
    train_loss_end: float
    heldout_loss_before: float | None = None
    heldout_loss_after: float | None = None
    history: list[tuple[int, float]] = field(default_factory=list)


class _PastFrames(torch.nn.Module):
    """The first T frames of a window: all that the control head's z_t reads (the dynamics are causal)."""

    def __init__(self, past_frames: int) -> None:
        super().__init__()
        self.past_frames = past_frames

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        return pixels[..., : self.past_frames, :, :, :]


def with_new_control_head(model: PFPModel, **control) -> PFPModel:
    """A copy of ``model`` with a freshly initialised control head of ``config.control`` changed by
    ``control`` (e.g. ``pool_size=4``) and every other part's weights (and freezing) as in ``model``."""
    return model.rebuilt(model.config.replace(control=control), fresh=("control",))


def imitation_loss(model: PFPModel) -> ConditionalImitationLoss:
    """The control term of ``model``'s config as a LossModule on its :meth:`~PFPModel.control_actor`."""
    actor = TensorDictSequential(
        TensorDictModule(_PastFrames(model.io.data.past_frames), in_keys=[keys.PIXELS], out_keys=[keys.PIXELS]),
        model.control_actor())
    # the head trains alone here: weight 1, whatever lambda_c the joint training used
    return ConditionalImitationLoss.from_config(actor, model.config, lambda_control=1.0)


def control_windows(model: PFPModel) -> int:
    """Frames a window needs for the control loss alone: T + N_c - 1."""
    return model.io.data.past_frames + model.io.data.control_horizon - 1


@torch.no_grad()
def heldout_loss(model: PFPModel, batches: list) -> float:
    """Mean :func:`imitation_loss` over held-out batches, the model in eval mode."""
    loss_fn, was = imitation_loss(model), model.training
    model.eval()
    value = sum(float(loss_fn(b)["loss_control"]) for b in batches) / max(len(batches), 1)
    model.train(was)
    return value


def fit_control_head(model: PFPModel, data: Paths, *, steps: int, batch_size: int | None = None, lr: float = 1e-3,
                     grad_clip: float = 5.0, seed: int = 0, eval_data: Paths | None = None,
                     eval_sequences: int = 64, progress: bool = True) -> ImitationResult:
    """Train ``model.parts["control"]`` for ``steps`` Adam steps on windows of ``data``; the rest stays fixed.

    Args:
        model: a :class:`PFPModel` (e.g. :func:`pfp_rl.training.checkpoint.load_model`); changed in place,
            left in eval mode.
        data: dataset folders (expert and DAgger data alike).
        batch_size: windows per step (default ``config.train.batch_size``).
        eval_data: held-out folders: the loss on ``eval_sequences`` fixed windows before and after.
    """
    if not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be a positive int, got {steps!r}.")
    cfg = model.config
    length = control_windows(model)
    batch_size = batch_size or cfg.train.batch_size
    # the head reads the features of any camera scale: DAgger data keep each scenario's own
    source = SequenceSampler(open_datasets(data, cfg, sequence_length=length, check_scale=False),
                             sequence_length=length, batch_size=batch_size, present_index=model.io.data.present_index)
    heldout = []
    if eval_data is not None:
        held = SequenceSampler(open_datasets(eval_data, cfg, sequence_length=length, check_scale=False),
                               sequence_length=length, batch_size=batch_size, present_index=model.io.data.present_index,
                               balanced=False)
        state = torch.get_rng_state()
        torch.manual_seed(1234)
        heldout = [held() for _ in range(math.ceil(eval_sequences / batch_size))]
        torch.set_rng_state(state)
    head = model.parts["control"]
    trainable = {p: p.requires_grad for p in model.parameters()}
    for p in model.parameters():
        p.requires_grad_(False)
    for p in head.parameters():
        p.requires_grad_(True)
    before = heldout_loss(model, heldout) if heldout else None
    model.eval()
    head.train()  # BatchNorm statistics of the frozen parts stay as trained
    loss_fn = imitation_loss(model)
    optimiser = torch.optim.Adam(head.parameters(), lr=lr)
    torch.manual_seed(seed)
    history: list[tuple[int, float]] = []
    bar = tqdm(range(steps), desc="imitate", unit="step", disable=not progress)
    for step in bar:
        loss = loss_fn(source())["loss_control"]
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(head.parameters(), grad_clip)
        optimiser.step()
        history.append((step, float(loss.detach())))
        bar.set_postfix(loss_control=f"{history[-1][1]:.3f}")
    bar.close()
    model.eval()
    for p, flag in trainable.items():
        p.requires_grad_(flag)
    tenth = max(steps // 10, 1)
    return ImitationResult(
        steps=steps, train_loss_start=sum(v for _, v in history[:tenth]) / tenth,
        train_loss_end=sum(v for _, v in history[-tenth:]) / tenth, heldout_loss_before=before,
        heldout_loss_after=heldout_loss(model, heldout) if heldout else None, history=history)


__all__ = ["ImitationResult", "control_windows", "fit_control_head", "heldout_loss", "imitation_loss",
           "with_new_control_head"]
