"""The protocol every simulated task here follows, so one evaluation loop drives them all.

A ``TaskEnv`` reports ``pixels/<camera>``, ``agent_pos`` and ``environment_state``, puts an honest
``is_success`` into ``info`` (lerobot-eval counts an episode without that key as a success), names
its instruction in ``task`` / ``task_description`` (where lerobot-eval looks), and renders only when
asked: ``step(action, render=False)`` skips the camera when the caller will not read the next frame.
An env whose expert can label any state implements ``expert_label`` (what ``dagger.py`` records).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

__all__ = ["TaskEnv"]


class TaskEnv(gym.Wrapper):
    task: str = ""

    @property
    def task_description(self) -> str:
        return self.task

    def observe(self, render: bool = True) -> dict[str, Any]:
        """The current observation (the camera only when ``render``)."""
        raise NotImplementedError

    def is_success(self, reward: float, info: dict[str, Any]) -> bool:
        raise NotImplementedError

    def render_camera(self) -> np.ndarray:
        """The camera image of the current state."""
        raise NotImplementedError

    def scene_state(self) -> np.ndarray:
        """What the camera sees of the state (the positions), for a copy of the env to render elsewhere."""
        raise NotImplementedError

    def render_scene(self, state: np.ndarray) -> np.ndarray:
        """The camera image of ``scene_state()`` from another copy of this env (this copy's state is lost)."""
        raise NotImplementedError

    def expert_label(self) -> np.ndarray:
        """The expert's action for the current state, however the episode got there (DAgger's labels)."""
        raise NotImplementedError(f"{type(self).__name__} has no expert that labels any state; DAgger needs one")

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        _, info = self.env.reset(seed=seed, options=options)
        return self.observe(), {**info, "is_success": False}

    def step(self, action: np.ndarray, render: bool = True) -> tuple[dict, float, bool, bool, dict]:
        _, reward, terminated, truncated, info = self.env.step(np.asarray(action, dtype=np.float32))
        info = {**info, "is_success": self.is_success(float(reward), info)}
        return self.observe(render), float(reward), bool(terminated), bool(truncated), info
