"""The one Markdown table writer of the tables that eval, drive, params, the study and the benchmarks print.

Examples:
    >>> print(markdown_table(["method", "mIoU"], [["Repeat frame", "0.43"], ["model", "0.47"]]))
    | method | mIoU |
    |---|---:|
    | Repeat frame | 0.43 |
    | model | 0.47 |
"""
from __future__ import annotations

from collections.abc import Sequence


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[object]], align: str | None = None) -> str:
    """A Markdown table: ``header``, then one line per row; ``align`` holds one letter per column, ``l``
    (left) or ``r`` (right), default the first column left and the others right (numbers)."""
    align = align or "l" + "r" * (len(header) - 1)
    if len(align) != len(header) or set(align) - {"l", "r"}:
        raise ValueError(f"align must hold one of 'l' / 'r' per column ({len(header)}), got {align!r}.")
    bad = [i for i, row in enumerate(rows) if len(row) != len(header)]
    if bad:
        raise ValueError(f"rows {bad[:5]} do not have the header's {len(header)} cells.")
    def line(cells: Sequence[object]) -> str:  # an empty cell is one space: "| **mean** | | 8 ep |"
        return "|" + "|".join(f" {cell} " if str(cell) else " " for cell in cells) + "|"

    separator = "|" + "".join("---:|" if a == "r" else "---|" for a in align)
    return "\n".join([line(header), separator, *map(line, rows)])


__all__ = ["markdown_table"]
