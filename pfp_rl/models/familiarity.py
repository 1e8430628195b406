"""How familiar a scene is to the windows a forecaster was fitted on: a gate for what it knows (issue 11, ours).

A forecast learned on the junctions returns the steering to straight after a bend, as the junctions' turns do; on
a racetrack's long curves that is wrong, and the last applied controls are the better guess (docs/LEARNING.md,
"The ego's own future"). Such a scene is also one the dynamics encode unlike any training window: the squared
Mahalanobis distance of z_t's channel means to the fitted windows' Gaussian separates the racetrack's tuning
windows from the junctions' (AUROC 0.99) and the highway's (1.00). :class:`FamiliarityGate` turns that distance
into a weight in [0, 1]: 1 up to the fitted windows' ``full_quantile`` of it, 0 from their ``none_quantile`` on,
linear between, so the forecast applies where the scene is one it was fitted on and falls back to the last
controls elsewhere. Unfitted, it is 1 everywhere (no gate).

Shapes:
    z [*, C, h, w] -> weight [*]
"""
from __future__ import annotations

import torch
from torch import nn

__all__ = ["FamiliarityGate"]


class FamiliarityGate(nn.Module):
    """A weight in [0, 1] per scene: how close z_t's channel means lie to the windows :meth:`fit` saw.

    Args:
        channels: C, the dynamics' channels.

    Examples:
        >>> gate = FamiliarityGate(2)
        >>> gate(torch.randn(3, 2, 4, 4)).tolist()  # unfitted: no gate
        [1.0, 1.0, 1.0]
        >>> _ = gate.fit(torch.randn(500, 2, 4, 4, generator=torch.Generator().manual_seed(0)))
        >>> gate(torch.full((1, 2, 4, 4), 10.0)).tolist()  # far from every fitted window
        [0.0]
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(channels))
        self.register_buffer("precision", torch.eye(channels))
        self.register_buffer("full_below", torch.tensor(0.0))
        self.register_buffer("none_above", torch.tensor(0.0))
        self.register_buffer("is_fitted", torch.tensor(False))

    @property
    def fitted(self) -> bool:
        return bool(self.is_fitted)

    def distance(self, z: torch.Tensor) -> torch.Tensor:
        """The squared Mahalanobis distance of z's channel means to the fitted Gaussian: [*, C, h, w] -> [*]."""
        x = z.mean((-1, -2)).to(self.mean.dtype) - self.mean
        return ((x @ self.precision) * x).sum(-1)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        if not self.fitted:
            return torch.ones(z.shape[:-3], dtype=z.dtype, device=z.device)
        weight = (self.none_above - self.distance(z)) / (self.none_above - self.full_below)
        return weight.clamp(0.0, 1.0).to(z.dtype)

    @torch.no_grad()
    def fit(self, z: torch.Tensor, *, full_quantile: float = 0.95, none_quantile: float = 0.99,
            ridge: float = 1e-4) -> dict[str, float]:
        """Fit the Gaussian of the channel means of ``z`` [N, C, h, w] (N > C) and the two thresholds on their own
        distances; ``ridge`` (a share of the mean variance) keeps the covariance invertible. Returns both."""
        c = self.mean.shape[0]
        if z.ndim != 4 or z.shape[1] != c or z.shape[0] <= c:
            raise ValueError(f"FamiliarityGate.fit needs windows z [N, C, h, w] of its {c} channels with N > C = {c} "
                             f"to estimate a covariance; got {tuple(z.shape)}. Encode more windows.")
        if not 0.0 < full_quantile < none_quantile <= 1.0:
            raise ValueError(f"The gate is full below the full_quantile of the fitted windows' distances and closed "
                             f"above the none_quantile: 0 < full_quantile < none_quantile <= 1; got {full_quantile} "
                             f"and {none_quantile}.")
        x = z.mean((-1, -2)).to(self.mean.dtype)
        mean = x.mean(0)
        covariance = torch.cov((x - mean).T).reshape(c, c)
        covariance += ridge * covariance.diagonal().mean() * torch.eye(c, dtype=x.dtype, device=x.device)
        self.mean.copy_(mean)
        self.precision.copy_(torch.linalg.inv(covariance))
        distances = self.distance(z)
        self.full_below.copy_(torch.quantile(distances, full_quantile))
        self.none_above.copy_(torch.quantile(distances, none_quantile))
        self.is_fitted.fill_(True)
        return {"full_below": float(self.full_below), "none_above": float(self.none_above)}
