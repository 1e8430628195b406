"""SHA-256 of named tensors: one digest for a checkpoint's weights and for a dataset's episode.

Examples:
    >>> import torch
    >>> from pfp_rl.checksum import tensors_checksum
    >>> a = tensors_checksum({"w": torch.zeros(2)})
    >>> a == tensors_checksum({"w": torch.zeros(2)}), a == tensors_checksum({"w": torch.ones(2)})
    (True, False)
"""
from __future__ import annotations

import hashlib

import torch


def tensors_checksum(tensors: dict[str, torch.Tensor]) -> str:
    """SHA-256 hex digest of ``tensors``' names, dtypes, shapes and bytes, in name order, so that a flipped
    byte, a renamed entry or a changed dtype or shape each changes it."""
    digest = hashlib.sha256()
    for name in sorted(tensors):
        tensor = tensors[name].detach().cpu().contiguous()
        digest.update(f"{name}:{tensor.dtype}:{tuple(tensor.shape)};".encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes() if tensor.numel() else b"")
    return digest.hexdigest()
