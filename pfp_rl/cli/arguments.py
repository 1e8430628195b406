"""argparse types that refuse impossible sizes before any work starts (exit 2 with the option's name).

Examples:
    >>> positive_int("3")
    3
    >>> positive_int("0")
    Traceback (most recent call last):
    argparse.ArgumentTypeError: expected an integer >= 1, got '0'
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path


def _number(text: str, kind: type, minimum: float, strict: bool, expected: str):
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
    if value != value or (value <= minimum if strict else value < minimum):  # NaN, or out of range
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """An int >= 1 (episodes, steps, sizes, counts)."""
    return _number(text, int, 1, False, "an integer >= 1")


def non_negative_int(text: str) -> int:
    """An int >= 0 (counts where 0 means none)."""
    return _number(text, int, 0, False, "an integer >= 0")


def positive_float(text: str) -> float:
    """A number > 0 (durations, time budgets, learning rates)."""
    return _number(text, float, 0.0, True, "a number > 0")


THREADS_HELP = "torch threads (default: torch's; 0 = torch's default); 1 is safest on a shared machine"


def add_threads_argument(parser: argparse.ArgumentParser, *, default: int | None = None,
                         help: str = THREADS_HELP) -> None:
    """``--threads N`` (N >= 0, 0 = torch's default), for :func:`apply_threads` to set before any work."""
    parser.add_argument("--threads", type=non_negative_int, default=default, metavar="N", help=help)


def apply_threads(threads: int | None) -> None:
    """``torch.set_num_threads(threads)``; None or 0 keep torch's default."""
    if threads:
        import torch

        torch.set_num_threads(threads)


def writable_folder(path, option: str) -> Path:
    """``path`` as a folder this process can write (created if missing), checked before any long work.

    Raises a ValueError naming ``option`` when it is a file or cannot be written.
    """
    folder = Path(path)
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"{option} {str(folder)!r} is a file; pass a folder (new or existing).")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".write-check-"):
            pass
    except OSError as error:
        raise ValueError(f"{option} {str(folder)!r} cannot be written ({error.strerror or error}); pass a folder "
                         "you can write to.") from None
    return folder


def checked_device(text: str | None) -> str | None:
    """A ``--device`` that torch knows and this machine has (None: the command's default)."""
    if text is None:
        return None
    import torch

    try:
        device = torch.device(text)
    except (RuntimeError, ValueError):
        raise ValueError(f"--device {text!r} is not a device torch knows; use cpu, cuda or cuda:N.") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {text!r}: this machine has no CUDA GPU that torch can use; use --device cpu.")
    if device.type == "cuda" and device.index is not None and device.index >= torch.cuda.device_count():
        raise ValueError(f"--device {text!r}: there are {torch.cuda.device_count()} CUDA device(s).")
    return text


__all__ = ["THREADS_HELP", "add_threads_argument", "apply_threads", "checked_device", "non_negative_int",
           "positive_float", "positive_int", "writable_folder"]
