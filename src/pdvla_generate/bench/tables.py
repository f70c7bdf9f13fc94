"""Markdown tables for the benchmark reports."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

__all__ = ["markdown_rows", "ratio", "wilson_interval", "yes_no"]


def markdown_rows(header: Sequence[str], rows: Iterable[Sequence[str]]) -> str:
    """A GitHub table: ``header``, then one line per row of already formatted cells."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def ratio(value: float) -> str:
    return f"{value:.2f}x"


def yes_no(flag: bool) -> str:
    return "yes" if flag else "NO"


def wilson_interval(successes: int, trials: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a rate (95% for z = 1.96): unlike the normal one it stays inside
    [0, 1] and is not empty at 0 or n successes, which a 50-episode success rate often hits."""
    if trials <= 0:
        return 0.0, 1.0
    p = successes / trials
    centre = (p + z * z / (2 * trials)) / (1 + z * z / trials)
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / (1 + z * z / trials)
    return max(0.0, centre - half), min(1.0, centre + half)
