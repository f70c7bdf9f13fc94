"""Argument types of the sim and bench commands, checked before anything heavy is imported."""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["dataset_root", "positive_int"]


def positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def dataset_root(text: str) -> Path:
    """``--dataset``: a recorded LeRobotDataset folder (or, for ``pdvla bench``, its ``export-arrays`` file),
    checked before anything heavy is imported."""
    root = Path(text)
    if root.suffix == ".npz" and root.is_file():
        return root
    if not (root / "meta" / "info.json").exists():
        raise argparse.ArgumentTypeError(
            f"{root} holds no LeRobotDataset (no meta/info.json); record one first: pdvla sim record --out {root}"
        )
    return root
