"""Multi-process training under ``torchrun``: process group, rank, device, and agreement checks.

``torchrun --nproc_per_node N -m pfp_rl.cli train ...`` sets ``RANK``, ``WORLD_SIZE`` and
``LOCAL_RANK``; :func:`init_distributed` reads them, picks gloo on CPU and nccl on GPU, and puts each
rank on its own GPU. Without those variables everything runs in one process, unchanged.
"""
from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn

__all__ = ["DistInfo", "init_distributed", "close_distributed", "any_rank", "weights_digest", "gather_digests"]


@dataclass(frozen=True)
class DistInfo:
    """Where this process stands: ``rank`` of ``world_size``, and the device it trains on."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0 logs and writes checkpoints."""
        return self.rank == 0


def default_device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def init_distributed(device: str | torch.device | None = None) -> DistInfo:
    """Join the process group that ``torchrun`` describes in the environment, if any.

    Args:
        device: ``"cpu"``, ``"cuda"`` or a specific device; default cuda if available. Under
            torchrun a CUDA device becomes ``cuda:LOCAL_RANK``.
    """
    device = torch.device(device) if device is not None else default_device()
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size <= 1:
        return DistInfo(device=device)
    rank, local_rank = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if device.type == "cuda":
        if torch.cuda.device_count() <= local_rank:
            raise RuntimeError(
                f"Rank {rank} needs GPU {local_rank} but {torch.cuda.device_count()} are visible; start "
                f"torchrun with --nproc_per_node <= the number of GPUs, or pass --device cpu."
            )
        device = torch.device("cuda", local_rank)
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return DistInfo(rank=rank, world_size=world_size, local_rank=local_rank, device=device)


def close_distributed(info: DistInfo) -> None:
    if info.distributed and dist.is_initialized():
        dist.destroy_process_group()


def barrier(info: DistInfo) -> None:
    if info.distributed:
        dist.barrier()


def any_rank(flag: bool, info: DistInfo) -> bool:
    """True on every rank when ``flag`` is True on any rank (e.g. a NaN loss), so all stop together."""
    if not info.distributed:
        return flag
    t = torch.tensor([float(flag)], device=info.device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item() > 0)


def broadcast_buffers(module: nn.Module, info: DistInfo) -> None:
    """Copy rank 0's buffers (BatchNorm running statistics) to every rank.

    ``DistributedDataParallel`` broadcasts them before each forward, but the forward then updates
    them with each rank's own batch, so after the last step they differ until synced.
    """
    if info.distributed:
        for buffer in module.buffers():
            dist.broadcast(buffer, src=0)


def weights_digest(module: nn.Module) -> str:
    """SHA-256 of every parameter and buffer, in order: equal digests mean bit-identical weights."""
    h = hashlib.sha256()
    for name, tensor in module.state_dict().items():
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().view(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def gather_digests(module: nn.Module, info: DistInfo) -> list[str]:
    """The :func:`weights_digest` of every rank, in rank order."""
    digest = weights_digest(module)
    if not info.distributed:
        return [digest]
    out: list[str | None] = [None] * info.world_size
    dist.all_gather_object(out, digest)
    return [str(d) for d in out]
