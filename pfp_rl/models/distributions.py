"""Present and future distributions P and F (section 3.4, appendix A.2).

Both are diagonal Gaussians over a latent of size L. Each input dynamics feature goes through two
stride-2 residual convolutions and a spatial average pool (weights shared across inputs); the
pooled vectors are concatenated and a dense layer gives (mu, sigma). sigma = softplus(.) + floor,
so it never collapses to exactly 0 (which would make the KL and the entropy infinite).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from pfp_rl.models.layers import ResidualBlock2d, flatten_batch, unflatten_batch


class GaussianHead(nn.Module):
    """Diagonal Gaussian parameters from ``num_inputs`` spatial feature maps.

    Args:
        in_channels: C_d, channels of each dynamics feature.
        num_inputs: how many feature maps are concatenated (1 for P, |J| for F).
        latent_dim: L.
        channels: channels of the two stride-2 residual convolutions (paper: 52, 52).
        min_scale: floor on sigma.

    Shapes:
        z: [*, num_inputs, C_d, h, w] -> (loc [*, L], scale [*, L] >= min_scale)
    """

    def __init__(
        self, in_channels: int, *, num_inputs: int, latent_dim: int, channels: tuple[int, ...], min_scale: float
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        previous = in_channels
        for c in channels:
            layers.append(ResidualBlock2d(previous, c, stride=2))
            previous = c
        self.encoder = nn.Sequential(*layers, nn.AdaptiveAvgPool2d(1), nn.Flatten())
        self.num_inputs = num_inputs
        self.latent_dim = latent_dim
        self.min_scale = min_scale
        self.dense = nn.Linear(num_inputs * previous, 2 * latent_dim)

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        assert z.shape[-4] == self.num_inputs, (z.shape, self.num_inputs)
        flat, lead = flatten_batch(z, 4)
        pooled = self.encoder(flat.flatten(0, 1)).unflatten(0, flat.shape[:2]).flatten(1)
        loc, raw_scale = self.dense(pooled).chunk(2, dim=-1)
        scale = F.softplus(raw_scale) + self.min_scale
        return unflatten_batch(loc, lead), unflatten_batch(scale, lead)


class PresentDistribution(nn.Module):
    """P(. | z_t): what could happen given the past.

    Args:
        present_index: index t of the present frame in the dynamics sequence (T - 1).

    Shapes:
        dynamics: [*, S, C_d, h, w] with S > present_index -> (loc [*, L], scale [*, L])
    """

    def __init__(self, in_channels: int, *, present_index: int, latent_dim: int, channels: tuple[int, ...],
                 min_scale: float) -> None:
        super().__init__()
        self.present_index = present_index
        self.head = GaussianHead(in_channels, num_inputs=1, latent_dim=latent_dim, channels=channels,
                                 min_scale=min_scale)

    def forward(self, dynamics: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        t = self.present_index
        return self.head(dynamics[..., t : t + 1, :, :, :])


class FutureDistribution(nn.Module):
    """F(. | z_t, z_{t+j}, j in J): what actually happened in this training sequence.

    Args:
        present_index: index t of the present frame (T - 1).
        offsets: J, offsets from t of the dynamics features it sees (``DataConfig.future_offsets``).

    Shapes:
        dynamics: [*, S, C_d, h, w] with S > present_index + max(J) -> (loc [*, L], scale [*, L])
    """

    def __init__(self, in_channels: int, *, present_index: int, offsets: tuple[int, ...], latent_dim: int,
                 channels: tuple[int, ...], min_scale: float) -> None:
        super().__init__()
        self.present_index = present_index
        self.register_buffer("indices", torch.tensor([present_index + j for j in offsets]), persistent=False)
        self.head = GaussianHead(in_channels, num_inputs=len(offsets), latent_dim=latent_dim, channels=channels,
                                 min_scale=min_scale)

    @property
    def required_frames(self) -> int:
        return int(self.indices.max()) + 1

    def forward(self, dynamics: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if dynamics.shape[-4] < self.required_frames:
            raise ValueError(
                f"The future distribution needs {self.required_frames} frames (T + N_f), got a sequence of "
                f"{dynamics.shape[-4]}. Sample sequences of the config's data.sequence_length, or use the "
                "present distribution (latent source 'present') when the future is not observed."
            )
        return self.head(dynamics.index_select(-4, self.indices))
