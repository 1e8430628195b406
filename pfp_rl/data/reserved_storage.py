"""A torchrl ``LazyMemmapStorage`` whose files hold their disk blocks from the moment they are created.

``LazyMemmapStorage`` creates its memmap files at full capacity but sparse: a disk block is taken only
when a page is first written through the mapping. If the disk has filled up by then (another process
wrote to it), the kernel cannot back the page and the process dies of SIGBUS, with no Python error and
no message. Reserving every block when the files are created (``posix_fallocate``) turns that into one
``OSError`` (ENOSPC) before any frame is written, which the caller reports and the next run recovers from.

Examples:
    >>> import torch, tempfile
    >>> from tensordict import TensorDict
    >>> from pfp_rl.data.reserved_storage import ReservedMemmapStorage
    >>> storage = ReservedMemmapStorage(4, scratch_dir=tempfile.mkdtemp())
    >>> storage.set(torch.arange(2), TensorDict({"x": torch.ones(2, 3)}, [2]))
    >>> storage.get(torch.arange(2))["x"].sum().item()
    6.0
"""
from __future__ import annotations

import os
from pathlib import Path

from torchrl.data import LazyMemmapStorage


def reserve_files(folder: str | os.PathLike) -> None:
    """Allocate the disk blocks of every memmap file under ``folder`` at its current size.

    Raises ``OSError`` (errno ENOSPC) if the disk cannot hold them. Where the OS has no
    ``posix_fallocate`` (macOS, Windows) this does nothing, and a full disk can still crash a writer there.
    """
    if not hasattr(os, "posix_fallocate"):
        return
    for file in sorted(Path(folder).rglob("*.memmap")):
        size = file.stat().st_size
        if size:
            with open(file, "r+b") as f:
                os.posix_fallocate(f.fileno(), 0, size)


class ReservedMemmapStorage(LazyMemmapStorage):
    """``LazyMemmapStorage`` that reserves its files' disk blocks when it creates them (on the first ``set``)."""

    def _init(self, data) -> None:  # torchrl's hook: the memmap files are created here, before the first write
        super()._init(data)
        reserve_files(self.scratch_dir)

    def forget_after(self, length: int) -> None:
        """Count only the first ``length`` rows (rows written after the last manifest, by a run that was then
        killed, are dropped); the files are not touched. torchrl has no public setter for the length, so
        this one place sets its private ``_len``."""
        if not 0 <= length <= len(self):
            raise ValueError(f"The storage at {str(self.scratch_dir)!r} holds {len(self)} rows, not the {length} "
                             "expected of it: its files do not hold what was written. Re-collect it.")
        self._len = length
