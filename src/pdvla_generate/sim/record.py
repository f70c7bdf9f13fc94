"""Scripted demonstrations into a local LeRobotDataset (v3), and back out as VLA training samples.

Only successful demonstrations are written: a failed one is dropped and counted, so a policy never
imitates a miss. The dataset is built in a temporary folder beside its target and renamed into
place when complete, so a crash mid-collection leaves any earlier dataset untouched and never a
half-written one.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from ..io import atomic_directory
from .episodes import ACTION, ENV_STATE, IMAGE_PREFIX, STATE, Episode

__all__ = [
    "RecordSummary",
    "dataset_features",
    "lerobot_frames",
    "load_lerobot_dataset",
    "record_dataset",
    "samples_from_lerobot",
]

SUMMARY_NAME = "pdvla_record.json"


def dataset_features(frame: dict[str, np.ndarray], use_videos: bool = False) -> dict[str, dict[str, Any]]:
    """LeRobot feature specs for one frame's keys (images as ``image`` or ``video``, the rest float32)."""
    features: dict[str, dict[str, Any]] = {}
    for key, value in frame.items():
        if key.startswith(IMAGE_PREFIX):
            kind = "video" if use_videos else "image"
            features[key] = {"dtype": kind, "shape": tuple(value.shape), "names": ["height", "width", "channels"]}
        else:
            names = [f"{key.rsplit('.', 1)[-1]}_{i}" for i in range(value.shape[0])]
            features[key] = {"dtype": "float32", "shape": tuple(value.shape), "names": names}
    return features


@dataclass
class RecordSummary:
    root: Path
    episodes: int
    frames: int
    failed: int
    failed_seeds: list[int]
    time_s: float


def record_dataset(
    collect: Callable[[int], Episode],
    seeds: Sequence[int],
    root: str | Path,
    repo_id: str,
    fps: int,
    robot_type: str | None = None,
    use_videos: bool = False,
    progress: bool = True,
    keep_failed: bool = False,
) -> RecordSummary:
    """Run ``collect(seed)`` for every seed and write the successful episodes to ``root``.

    ``root`` is replaced only when the whole dataset has been written; ``pdvla_record.json`` beside
    LeRobot's metadata says which seeds failed. ``keep_failed`` writes failed episodes too (DAgger
    rollouts: their frames carry the expert's labels whatever the rollout reached); they are still
    counted and listed.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    start = time.perf_counter()
    root = Path(root)
    dataset = None
    frames = kept = 0
    failed: list[int] = []
    bar = tqdm(seeds, desc=f"record {repo_id}", disable=not progress)
    with atomic_directory(root) as tmp:
        tmp.rmdir()  # LeRobotDataset.create insists on making the folder itself
        try:
            for seed in bar:
                episode = collect(int(seed))
                if not episode.success:
                    failed.append(int(seed))
                if episode.success or keep_failed:
                    if dataset is None:
                        features = dataset_features(episode.frames[0], use_videos)
                        dataset = LeRobotDataset.create(
                            repo_id, fps, features, root=tmp, robot_type=robot_type, use_videos=use_videos
                        )
                    for frame in episode.frames:
                        dataset.add_frame({**frame, "task": episode.task})
                    dataset.save_episode()
                    frames += len(episode)
                    kept += 1
                bar.set_postfix(kept=kept, failed=len(failed))
        except BaseException:
            if dataset is not None:  # flush LeRobot's writers now, or they write into the removed temp folder later
                dataset.finalize()
            raise
        if dataset is None:
            raise RuntimeError(f"all {len(failed)} demonstrations failed; nothing to record (seeds {failed[:10]}...)")
        dataset.finalize()
        summary = {"episodes": kept, "frames": frames, "failed": len(failed), "failed_seeds": failed}
        (tmp / SUMMARY_NAME).write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    return RecordSummary(root, kept, frames, len(failed), failed, time.perf_counter() - start)


def load_lerobot_dataset(root: str | Path, repo_id: str | None = None) -> Any:
    """A local LeRobotDataset (nothing from the Hub); ``repo_id`` defaults to the folder name."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    if not (root / "meta" / "info.json").exists():
        raise FileNotFoundError(f"{root} holds no LeRobotDataset (meta/info.json is missing); record one first")
    return LeRobotDataset(repo_id or root.name, root=root)


def _to_numpy(value: Any) -> np.ndarray:
    return value.numpy() if hasattr(value, "numpy") else np.asarray(value)


def lerobot_frames(
    dataset: Any,
    chunk_size: int,
    state_keys: Sequence[str] = (STATE, ENV_STATE),
    camera_keys: Sequence[str] | None = None,
    episodes: Sequence[int] | None = None,
    every: int = 1,
    per_episode: int | None = None,
) -> Iterator[tuple[int, int, Any]]:
    """``(episode, frame, VLASample)`` for every ``every``-th frame of each episode (at most
    ``per_episode`` of them): its images, task, concatenated state and the chunk of the next
    ``chunk_size`` actions of the same episode (padded with its last action)."""
    from ..vla.train_vla import VLASample, chunk_actions

    if every < 1:
        raise ValueError(f"every must be >= 1 (keep every k-th frame), got {every}")
    table = dataset.hf_dataset.with_format(None)
    cameras = list(camera_keys if camera_keys is not None else dataset.meta.camera_keys)
    keys = [k for k in state_keys if k in dataset.meta.features]
    episode_index = np.asarray(table["episode_index"])
    tasks = dataset.meta.tasks.index.tolist()
    task_index = np.asarray(table["task_index"])
    actions = np.asarray(table[ACTION], dtype=np.float64)
    states = np.concatenate([np.asarray(table[k], dtype=np.float64) for k in keys], axis=1) if keys else None
    wanted = np.unique(episode_index) if episodes is None else np.asarray(episodes)
    for ep in wanted:
        rows = np.flatnonzero(episode_index == ep)
        chunks = chunk_actions(actions[rows], chunk_size)
        for frame in list(range(0, len(rows), every))[:per_episode]:
            row = rows[frame]
            item = dataset[int(row)] if cameras else None
            images = [_image_hwc(item[c]) for c in cameras] if cameras else []
            state = None if states is None else states[row]
            yield int(ep), frame, VLASample(images, tasks[int(task_index[row])], state, chunks[frame])


def samples_from_lerobot(
    dataset: Any,
    chunk_size: int,
    state_keys: Sequence[str] = (STATE, ENV_STATE),
    camera_keys: Sequence[str] | None = None,
    episodes: Sequence[int] | None = None,
) -> Any:
    """A ``VLADataset`` of every frame of a LeRobotDataset (see :func:`lerobot_frames`)."""
    from ..vla.train_vla import VLADataset

    frames = lerobot_frames(dataset, chunk_size, state_keys, camera_keys, episodes)
    return VLADataset([sample for _, _, sample in frames])


def export_arrays(dataset: Any, out: str | Path, chunk_size: int) -> Path:
    """Every frame of a LeRobotDataset as the arrays ``python -m pdvla_generate.vla.train_vla`` trains on
    (images ``[N, K, H, W, 3]`` uint8, instructions, states, action chunks ``[N, m, D]``) plus each frame's
    ``episode_index`` and ``frame_index``, in one ``.npz`` written atomically. With them the VLA trains and
    ``pdvla bench`` replays on any transformers release, outside the one LeRobot pins."""
    import io

    from ..io import atomic_write_bytes

    columns: dict[str, list[Any]] = {k: [] for k in ("images", "instructions", "states", "actions", "episode_index")}
    frames = []
    for episode, frame, sample in lerobot_frames(dataset, chunk_size):
        columns["images"].append(np.stack(sample.images))
        columns["instructions"].append(sample.instruction)
        columns["states"].append(sample.state)
        columns["actions"].append(sample.actions)
        columns["episode_index"].append(episode)
        frames.append(frame)
    if not frames:
        raise ValueError("the dataset holds no frames to export")
    arrays = {k: np.asarray(v) for k, v in columns.items() if k != "states" or v[0] is not None}
    buffer = io.BytesIO()
    np.savez(buffer, **arrays, frame_index=np.asarray(frames))
    return atomic_write_bytes(out, buffer.getvalue())


def load_arrays(path: str | Path) -> dict[str, np.ndarray]:
    """The arrays of :func:`export_arrays` (no pickled objects), checked for the keys a replay needs."""
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    missing = sorted({"images", "instructions", "actions", "episode_index", "frame_index"} - set(arrays))
    if missing:
        raise ValueError(f"{path} lacks {missing}: write it with `pdvla sim export-arrays --dataset ... --out {path}`")
    return arrays


def _image_hwc(value: Any) -> np.ndarray:
    """LeRobot hands images as float CHW in [0, 1]; the VLA processor takes uint8 HWC arrays."""
    arr = _to_numpy(value)
    if arr.ndim == 3 and arr.shape[0] in (1, 3) and arr.shape[-1] not in (1, 3):
        arr = np.moveaxis(arr, 0, -1)
    if arr.dtype != np.uint8:
        arr = np.clip(np.rint(arr * 255.0), 0, 255).astype(np.uint8)
    return arr
