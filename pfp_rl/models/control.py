"""Control head C (section 3.5) with conditional-imitation branches (Codevilla et al. 2018).

z_t is compressed by stride-2 convolutions and pooled, then shared dense layers feed one branch per
high-level command; the branch of the given command regresses (v, v_dot, theta, theta_dot).

Departure from the paper: its dense stack [1024, 512, 256, 128, 64, 32, 16, 4] has no command
input; to follow a route we split it into a shared trunk and one branch per command. The spatial
map is average-pooled to a ``pool_size`` x ``pool_size`` grid and flattened before the dense layers
(the paper does not say how it flattens), which keeps the head's size independent of the image
resolution. ``pool_size=1`` (a global average) forgets where in the view things are — on which side
the lane curves, how far ahead the next car is — which is what steering and braking depend on.
"""
from __future__ import annotations

import torch
from torch import nn

from pfp_rl.models.layers import ConvBnReLU, flatten_batch, unflatten_batch

CONTROL_OUTPUTS: tuple[str, ...] = ("speed", "acceleration", "steering", "steering_rate")


def _mlp(in_features: int, widths: tuple[int, ...]) -> tuple[nn.Sequential, int]:
    layers: list[nn.Module] = []
    for width in widths:
        layers += [nn.Linear(in_features, width), nn.ReLU(inplace=True)]
        in_features = width
    return nn.Sequential(*layers), in_features


class ControlHead(nn.Module):
    """From the present dynamics feature and a command to (v, v_dot, theta, theta_dot).

    Args:
        in_channels: C_d.
        num_commands: number of command branches.
        conv_channels: stride-2 convolutions (paper: 64, 32).
        trunk: shared dense layers.
        branch: dense layers of each command branch, before the final layer to 4 outputs.
        pool_size: the compressed map is average-pooled to pool_size x pool_size, then flattened.
        speed_offset, speed_scale, steering_scale: the outputs are ``offset + scale * branch output``
            (speed and acceleration in speed units, steering and its rate in steering units), so the
            network works in the data's normalised units and answers in m/s and rad. Defaults: raw.
        speed_input: the ego's measured speed, ``(speed - speed_offset) / speed_scale``, is one more input of
            the trunk (conditional imitation's measurement input); the calls then pass ``speed``.

    Shapes:
        z: [*, C_d, h, w], command: [*] int64, speed: [*, 1] m/s (with ``speed_input``) -> [*, 4] (speed,
        acceleration, steering, steering_rate)
    """

    def __init__(
        self, in_channels: int, *, num_commands: int, conv_channels: tuple[int, ...], trunk: tuple[int, ...],
        branch: tuple[int, ...], pool_size: int = 1, speed_offset: float = 0.0, speed_scale: float = 1.0,
        steering_scale: float = 1.0, speed_input: bool = False,
    ) -> None:
        super().__init__()
        # Not persistent: the values come from the config, and checkpoints stay as they were.
        self.register_buffer("output_offset", torch.tensor([speed_offset, 0.0, 0.0, 0.0]), persistent=False)
        self.register_buffer("output_scale", torch.tensor([speed_scale, speed_scale, steering_scale, steering_scale]),
                             persistent=False)
        convs: list[nn.Module] = []
        previous = in_channels
        for c in conv_channels:
            convs.append(ConvBnReLU(previous, c, stride=2))
            previous = c
        self.encoder = nn.Sequential(*convs, nn.AdaptiveAvgPool2d(pool_size), nn.Flatten())
        self.speed_input = speed_input
        self.trunk, features = _mlp(previous * pool_size * pool_size + int(speed_input), trunk)
        self.num_commands = num_commands
        self.branches = nn.ModuleList()
        for _ in range(num_commands):
            body, width = _mlp(features, branch)
            self.branches.append(nn.Sequential(body, nn.Linear(width, len(CONTROL_OUTPUTS))))

    def forward_all(self, z: torch.Tensor, speed: torch.Tensor | None = None) -> torch.Tensor:
        """Outputs of every branch: [*, C_d, h, w] (and speed [*, 1]) -> [*, num_commands, 4]."""
        flat, lead = flatten_batch(z, 3)
        features = self.encoder(flat)
        if self.speed_input:
            if speed is None or speed.shape != (*lead, 1):
                raise ValueError(f"This control head reads the ego's speed (control.speed_input=True): pass speed "
                                 f"[*, 1] in m/s with * = {tuple(lead)}, got "
                                 f"{None if speed is None else tuple(speed.shape)}.")
            measured = (speed.reshape(-1, 1).to(features.dtype) - self.output_offset[0]) / self.output_scale[0]
            features = torch.cat([features, measured], dim=-1)
        shared = self.trunk(features)
        outputs = torch.stack([b(shared) for b in self.branches], dim=1) * self.output_scale + self.output_offset
        return unflatten_batch(outputs, lead)

    def forward(self, z: torch.Tensor, command: torch.Tensor, speed: torch.Tensor | None = None) -> torch.Tensor:
        lead = z.shape[:-3]
        if command.shape != lead:
            raise ValueError(
                f"command must have the batch shape {tuple(lead)} of z, got {tuple(command.shape)}."
            )
        if command.numel() and (int(command.min()) < 0 or int(command.max()) >= self.num_commands):
            raise ValueError(
                f"command values must be in [0, {self.num_commands}), got values in "
                f"[{int(command.min())}, {int(command.max())}]; see pfp_rl.envs.expert.COMMANDS."
            )
        outputs = self.forward_all(z, speed)
        index = command.long()[..., None, None].expand(*lead, 1, outputs.shape[-1])
        return outputs.gather(-2, index).squeeze(-2)
