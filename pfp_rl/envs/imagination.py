"""One imagined step of the future predictor and decoders: the world model's transition."""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from pfp_rl.models.decoders import FutureDecoders
from pfp_rl.models.present_path import PresentAnchoredDecoders

PREDICTIONS: tuple[str, ...] = FutureDecoders.HEADS
"""What an imagined step can decode, in this order."""


class AnchoredImaginationStep(nn.Module):
    """One imagined step of a model with a present path: the future feature, then the present frame's
    prediction moved by the composed displacement and corrected (:meth:`PresentAnchoredDecoders.step`).

    Shapes:
        hidden [*, D, C_d, h, w], latent [*, L], the anchor entries ([*, K + 1 | 1 | 2, H, W]),
        displacement [*, 2, H, W], action [*, A] (ignored unless action-conditioned) -> hidden, the
        displacement and the decoded ``outputs``, each [*, C, H, W]
    """

    def __init__(self, predictor: nn.Module, decoders: PresentAnchoredDecoders, *,
                 outputs: Sequence[str] = PREDICTIONS) -> None:
        super().__init__()
        self.predictor, self.decoders = predictor, decoders
        self.outputs = tuple(outputs)

    def forward(self, hidden, latent, present, keep, observed_flow, displacement, action=None):
        g, hidden = self.predictor.step(latent, hidden, action if self.predictor.action_dim else None)
        anchor = {"present": present, "keep": keep, "observed_flow": observed_flow}
        segmentation, depth, flow, displacement = self.decoders.step(g, anchor, displacement)
        decoded = {"segmentation": segmentation, "depth": depth, "flow": flow}
        return (hidden, displacement, *(decoded[o] for o in self.outputs))


class ImaginationStep(nn.Module):
    """One imagined step with the model's own future predictor and decoders.

    Shapes:
        hidden [*, D, C_d, h, w], latent [*, L], action [*, A] (ignored unless action-conditioned)
        -> hidden [*, D, C_d, h, w] and the decoded ``outputs`` of :data:`PREDICTIONS`, each
        [*, C, H, W]
    """

    def __init__(self, predictor: nn.Module, decoders: nn.Module, *, outputs: Sequence[str] = PREDICTIONS) -> None:
        super().__init__()
        self.predictor, self.decoders = predictor, decoders
        self.outputs = tuple(outputs)

    def forward(self, hidden: torch.Tensor, latent: torch.Tensor, action: torch.Tensor | None = None):
        g, hidden = self.predictor.step(latent, hidden, action if self.predictor.action_dim else None)
        return (hidden, *self.decoders.decode(g, self.outputs))


__all__ = ["PREDICTIONS", "AnchoredImaginationStep", "ImaginationStep"]
