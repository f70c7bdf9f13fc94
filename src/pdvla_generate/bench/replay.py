"""Observations replayed from a recorded dataset, at a policy's query times: what ``pdvla bench`` and
``pdvla bench batches`` decode. A LeRobotDataset needs lerobot; the ``.npz`` that ``pdvla sim export-arrays``
writes from one does not."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["Observation", "replay_observations"]


@dataclass
class Observation:
    episode: int
    frame: int
    images: list[Any]
    instruction: str
    state: np.ndarray | None



def replay_observations(
    dataset_root: str | Path,
    chunk_size: int,
    state_keys: Sequence[str],
    camera_keys: Sequence[str],
    episodes: int,
    per_episode: int,
    every: int,
) -> list[Observation]:
    """Every ``every``-th frame (a policy's query times) of the first episodes of a LeRobotDataset, or of the
    ``.npz`` that ``pdvla sim export-arrays`` wrote from one (no lerobot needed)."""
    if Path(dataset_root).suffix == ".npz":
        return _replay_arrays(dataset_root, episodes, per_episode, every)
    try:
        from ..sim.record import lerobot_frames, load_lerobot_dataset
    except ImportError as err:  # pragma: no cover - the sim extra is missing
        raise SystemExit(f"replaying a LeRobotDataset needs lerobot ({err}); use .venv-sim/bin/pdvla") from err
    try:
        dataset = load_lerobot_dataset(dataset_root)
    except FileNotFoundError as err:
        raise SystemExit(
            f"--dataset: {err}. Record one with `pdvla sim record --env so101 --episodes 8 --first-seed 5000 "
            f"--out {dataset_root}`"
        ) from err
    missing = [k for k in [*state_keys, *camera_keys] if k not in dataset.meta.features]
    if missing:
        raise SystemExit(f"--dataset {dataset_root} lacks the features the policy reads: {missing}")
    chosen = sorted({int(e) for e in dataset.hf_dataset.with_format(None)["episode_index"]})[:episodes]
    frames = lerobot_frames(dataset, chunk_size, state_keys, camera_keys, chosen, every, per_episode)
    return [Observation(ep, frame, s.images, s.instruction, s.state) for ep, frame, s in frames]


def _replay_arrays(path: str | Path, episodes: int, per_episode: int, every: int) -> list[Observation]:
    from ..sim.record import load_arrays

    try:
        data = load_arrays(path)
    except (OSError, ValueError) as err:
        raise SystemExit(f"--dataset: {err}") from err
    chosen = sorted(set(data["episode_index"].tolist()))[:episodes]
    out = []
    for episode in chosen:
        rows = np.flatnonzero((data["episode_index"] == episode) & (data["frame_index"] % every == 0))[:per_episode]
        for row in rows:
            state = data["states"][row] if "states" in data else None
            text = str(data["instructions"][row])
            out.append(Observation(int(episode), int(data["frame_index"][row]), list(data["images"][row]), text, state))
    return out

