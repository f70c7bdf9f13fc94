"""Markdown tables for the benchmark reports."""

from __future__ import annotations

from collections.abc import Iterable, Sequence

__all__ = ["markdown_rows", "ratio", "yes_no"]


def markdown_rows(header: Sequence[str], rows: Iterable[Sequence[str]]) -> str:
    """A GitHub table: ``header``, then one line per row of already formatted cells."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def ratio(value: float) -> str:
    return f"{value:.2f}x"


def yes_no(flag: bool) -> str:
    return "yes" if flag else "NO"
