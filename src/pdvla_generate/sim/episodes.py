"""One recorded demonstration or rollout, in LeRobot's feature names.

Experts (``so101.py``, ``aloha.py``) produce ``Episode`` objects; ``record.py`` writes them into a
LeRobotDataset and ``evaluate.py`` compares rollouts. Keeping the exchange format this small keeps
the experts free of any dataset code.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["ACTION", "ENV_STATE", "IMAGE_PREFIX", "STATE", "Episode", "expert_episode", "observation_frame"]

ACTION = "action"
STATE = "observation.state"
ENV_STATE = "observation.environment_state"
IMAGE_PREFIX = "observation.images."


@dataclass
class Episode:
    """Frames (one dict per control step: observation before the step and the action taken) and outcome.

    Frame keys are LeRobot feature names: ``observation.images.<camera>`` (uint8 ``H x W x 3``),
    ``observation.state`` and ``observation.environment_state`` (float32) and ``action`` (float32).
    """

    task: str
    seed: int
    frames: list[dict[str, np.ndarray]] = field(default_factory=list)
    success: bool = False

    def __len__(self) -> int:
        return len(self.frames)

    def actions(self) -> np.ndarray:
        """All actions ``[T, D]``."""
        return np.stack([f[ACTION] for f in self.frames]) if self.frames else np.zeros((0, 0), np.float32)

    def cameras(self) -> list[str]:
        """Camera names present in the frames."""
        return [k[len(IMAGE_PREFIX) :] for k in self.frames[0] if k.startswith(IMAGE_PREFIX)] if self.frames else []


def observation_frame(obs: dict[str, Any]) -> dict[str, np.ndarray]:
    """An env observation under LeRobot's feature names."""
    frame = {
        STATE: np.asarray(obs["agent_pos"], np.float32),
        ENV_STATE: np.asarray(obs["environment_state"], np.float32),
    }
    frame.update({IMAGE_PREFIX + cam: img for cam, img in obs.get("pixels", {}).items()})
    return frame


def expert_episode(env: Any, seed: int) -> Episode:
    """An env's own scripted expert (``env.expert_label()``) from ``reset(seed)`` until it ends; the success is
    the last step's ``info["is_success"]``. The Meta-World and LIBERO envs record their demonstrations so."""
    obs, _ = env.reset(seed=seed)
    episode = Episode(env.task_description, seed)
    done = False
    while not done:
        action = env.expert_label()
        episode.frames.append({**observation_frame(obs), ACTION: action})
        obs, _, terminated, truncated, info = env.step(action)
        episode.success = bool(info["is_success"])
        done = terminated or truncated
    return episode
