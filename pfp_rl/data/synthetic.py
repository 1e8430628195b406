"""Random batches with the shapes and dtypes of real samples, for smoke tests and benchmarks.

They carry no driving signal: train on data from :mod:`pfp_rl.data.dataset`.
"""
from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDict

from pfp_rl import keys
from pfp_rl.config.pfp_config import PFPConfig


def random_batch(
    config: PFPConfig, batch_size: int | tuple[int, ...] = 2, *, frames: int | None = None, seed: int = 0,
    device: torch.device | str | None = None,
) -> TensorDict:
    """A TensorDict of batch ``[B]`` whose entries are ``[B, S, ...]`` as sampled from the replay buffer.

    Args:
        config: gives H, W, classes, commands and S = T + N_f (``frames`` overrides S).
        batch_size: B, an int or a tuple of leading dims.
        seed: seed of the generator, so two calls with the same seed are equal.
    """
    g = torch.Generator().manual_seed(seed)
    lead = (batch_size,) if isinstance(batch_size, int) else tuple(batch_size)
    s = frames or config.data.sequence_length
    h, w = config.data.image_size
    shape = (*lead, s)
    td = TensorDict(
        {
            keys.PIXELS: torch.randint(0, 256, (*shape, 3, h, w), generator=g, dtype=torch.uint8),
            keys.SEGMENTATION: torch.randint(0, config.data.num_classes, (*shape, h, w), generator=g),
            keys.DEPTH: torch.rand(*shape, 1, h, w, generator=g) * 30 + 1,
            keys.DEPTH_VALID: torch.rand(*shape, 1, h, w, generator=g) > 0.2,
            keys.FLOW: torch.randn(*shape, 2, h, w, generator=g),
            keys.FLOW_VALID: torch.rand(*shape, 1, h, w, generator=g) > 0.2,
            keys.SPEED: torch.rand(*shape, 1, generator=g) * 20,
            keys.STEERING: (torch.rand(*shape, 1, generator=g) - 0.5) * 0.4,
            keys.ACCELERATION: torch.randn(*shape, 1, generator=g),
            keys.ACTION: torch.rand(*shape, 2, generator=g) * 2 - 1,
            keys.COMMAND: torch.randint(0, config.data.num_commands, shape, generator=g),
        },
        batch_size=lead,
    )
    return td.to(device) if device is not None else td


def random_sampler(config: PFPConfig) -> Callable[[], TensorDict]:
    """A training sampler of :func:`random_batch` batches of ``config.train.batch_size``, each seeded from
    torch's global RNG as the real sampler's windows are, so a resumed run sees the same batches.

    Examples:
        >>> sample = random_sampler(PFPConfig.preset("debug"))
        >>> sample()["pixels"].shape
        torch.Size([2, 7, 3, 32, 32])
    """
    def sample() -> TensorDict:
        return random_batch(config, config.train.batch_size, seed=int(torch.randint(0, 2**31, ())))

    return sample


__all__ = ["random_batch", "random_sampler"]
