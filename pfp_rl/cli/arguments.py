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


__all__ = ["non_negative_int", "positive_float", "positive_int"]
