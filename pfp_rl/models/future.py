"""Future predictor G (section 3.3): [ConvGRU + spatial residual convs] x D.

g_t^{t+i} = G(u_t^{t+i}, g_t^{t+i-1}) with g_t^t = z_t. The input u is the latent eta broadcast over
space, the same sample at every step (u = 0 for the deterministic model).

Our extension for planning (not in the paper): with ``action_dim > 0`` the action of each future step
is broadcast over space and concatenated to u, so imagined futures depend on what the ego does.

The recurrent state holds the hidden map of each of the D ConvGRUs, all initialised with z_t.
"""
from __future__ import annotations

import torch
from torch import nn

from pfp_rl.models.layers import ResidualBlock2d, flatten_batch, unflatten_batch


class ConvGRUCell(nn.Module):
    """Convolutional GRU cell (Ballas et al. 2016).

    The gates are plain convolutions (no BatchNorm: normalising a recurrent state across the batch
    makes a rollout depend on its batch-mates).

    Shapes:
        x: [N, C_in, h, w], h: [N, C_h, h, w] -> [N, C_h, h, w]
    """

    def __init__(self, input_channels: int, hidden_channels: int, *, kernel_size: int = 3) -> None:
        super().__init__()
        padding = kernel_size // 2
        self.gates = nn.Conv2d(input_channels + hidden_channels, 2 * hidden_channels, kernel_size, padding=padding)
        self.candidate = nn.Conv2d(input_channels + hidden_channels, hidden_channels, kernel_size, padding=padding)

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        update, reset = torch.sigmoid(self.gates(torch.cat([x, h], dim=1))).chunk(2, dim=1)
        candidate = torch.tanh(self.candidate(torch.cat([x, reset * h], dim=1)))
        return (1 - update) * h + update * candidate


class FuturePredictor(nn.Module):
    """Convolutional recurrent network unrolling z_t into future features.

    Args:
        hidden_channels: C_d, channels of z_t and of the future features.
        latent_dim: L, size of the latent (the GRU input).
        layers: D, repeats of [ConvGRU + residual convs] (paper: 5).
        residual_convs: spatial residual convolutions after each ConvGRU (paper: 3).
        action_dim: 0 for the paper's model; > 0 to condition each step on an action (our extension).

    Shapes:
        initial_state(z_t [*, C_d, h, w]) -> state [*, D, C_d, h, w]
        step(latent [*, L], state [*, D, C_d, h, w], action [*, A] | None) -> (g [*, C_d, h, w], state)
        rollout(latent [*, L], z_t [*, C_d, h, w], steps=n, actions [*, n, A] | None) -> g [*, n, C_d, h, w]

    Examples:
        >>> g = FuturePredictor(16, latent_dim=4, layers=2, residual_convs=1)
        >>> g.rollout(torch.zeros(3, 4), torch.zeros(3, 16, 8, 8), steps=5).shape
        torch.Size([3, 5, 16, 8, 8])
    """

    def __init__(
        self, hidden_channels: int, *, latent_dim: int, layers: int = 5, residual_convs: int = 3, action_dim: int = 0
    ) -> None:
        super().__init__()
        self.hidden_channels = hidden_channels
        self.latent_dim = latent_dim
        self.action_dim = action_dim
        self.layers = layers
        input_channels = latent_dim + action_dim
        self.grus = nn.ModuleList(
            ConvGRUCell(input_channels if d == 0 else hidden_channels, hidden_channels) for d in range(layers)
        )
        self.spatial = nn.ModuleList(
            nn.Sequential(*(ResidualBlock2d(hidden_channels) for _ in range(residual_convs))) for _ in range(layers)
        )

    def initial_state(self, z: torch.Tensor) -> torch.Tensor:
        """g_t^t = z_t for every ConvGRU layer."""
        return z.unsqueeze(-4).expand(*z.shape[:-3], self.layers, *z.shape[-3:]).contiguous()

    def _input(self, latent: torch.Tensor, action: torch.Tensor | None) -> torch.Tensor:
        if self.action_dim:
            if action is None:
                raise ValueError(
                    f"This future predictor is action-conditioned (action_dim={self.action_dim}) but no action "
                    "was given; pass the action of each future step."
                )
            if action.shape[-1] != self.action_dim:
                raise ValueError(f"Expected actions of size {self.action_dim}, got shape {tuple(action.shape)}.")
            return torch.cat([latent, action.to(latent.dtype)], dim=-1)
        return latent

    def step(
        self, latent: torch.Tensor, state: torch.Tensor, action: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One future step: returns the future feature g and the next recurrent state."""
        flat_state, lead = flatten_batch(state, 4)
        u = self._input(latent, action).reshape(flat_state.shape[0], -1)
        x = u[:, :, None, None].expand(-1, -1, *flat_state.shape[-2:])
        hidden = []
        for d in range(self.layers):
            h = self.grus[d](x, flat_state[:, d])
            hidden.append(h)
            x = self.spatial[d](h)
        return unflatten_batch(x, lead), unflatten_batch(torch.stack(hidden, dim=1), lead)

    def rollout(
        self, latent: torch.Tensor, z: torch.Tensor, *, steps: int, actions: torch.Tensor | None = None
    ) -> torch.Tensor:
        """N_f steps from z_t with the same latent at every step."""
        if actions is not None and actions.shape[-2] < steps:
            raise ValueError(f"rollout of {steps} steps needs {steps} actions, got shape {tuple(actions.shape)}.")
        state = self.initial_state(z)
        outputs = []
        for i in range(steps):
            g, state = self.step(latent, state, None if actions is None else actions[..., i, :])
            outputs.append(g)
        return torch.stack(outputs, dim=-4)
