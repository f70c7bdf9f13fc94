"""Meta-World (v3, through LeRobot's ``lerobot.envs.metaworld``) for multi-task demonstrations and evaluation.

LeRobot's ``MetaworldEnv`` is the env here; this subclass changes only what a policy on this CPU and
``lerobot-eval`` need:

* its ``observation_width/height`` never reach the renderer, which draws 480 x 480 with shadows and
  4x multisampling (~106 ms a frame here). :class:`MetaWorldTask` renders ``image_size`` pixels with
  shadows and multisampling off (~14 ms at 64 x 64);
* ``pixels_agent_pos`` reports the hand and gripper (4 numbers) and the camera, not where the objects
  or the goal are. The observation adds ``environment_state`` (:func:`environment_state`), as the
  SO-101 and ALOHA wrappers do;
* the episode length is LeRobot's fixed 500 steps; here it is the config's ``episode_length``;
* ``expert_label`` is metaworld's own scripted policy (``SawyerXV3Policy``) on the current raw
  observation, so the same expert records demonstrations and labels DAgger's states.

Tasks are metaworld's v3 names (``reach-v3``), LeRobot's difficulty groups (``easy``, ...) or ``mt10``
(metaworld's MT10: the ten tasks of :data:`MT10`), comma-separated; unknown names are refused with the list.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from .episodes import Episode, expert_episode

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
from lerobot.envs import metaworld as lerobot_metaworld  # noqa: E402

__all__ = [
    "CAMERA",
    "ENV_STATE_DIM",
    "MAX_STEPS",
    "MT10",
    "STATE_DIM",
    "MetaWorldTask",
    "TaskCycle",
    "collect_metaworld_episode",
    "environment_state",
    "make_metaworld_env",
    "resolve_tasks",
]

MT10 = (
    "reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "drawer-open-v3", "drawer-close-v3",
    "button-press-topdown-v3", "peg-insert-side-v3", "window-open-v3", "window-close-v3",
)  # fmt: skip
GROUPS: dict[str, tuple[str, ...]] = {
    "mt10": MT10,
    **{name: tuple(tasks) for name, tasks in lerobot_metaworld.DIFFICULTY_TO_TASKS.items()},
}
CAMERA = "top"  # LeRobot's name for the corner2 view ("pixels/top")
MAX_STEPS = 200  # the experts need 41-119 steps on MT10
STATE_DIM = 4  # hand position (3) and gripper opening: LeRobot's agent_pos
ENV_STATE_DIM = 19  # object 1 position (3) and quaternion (4), object 2 position (3), goal (3), two errors (3, 3)


def resolve_tasks(spec: str | Sequence[str]) -> list[str]:
    """Task names from metaworld names, LeRobot's difficulty groups and ``mt10``, in order, without repeats."""
    items = [t.strip() for t in spec.split(",")] if isinstance(spec, str) else list(spec)
    tasks: list[str] = []
    for item in filter(None, items):
        name = item.removeprefix("metaworld-")
        found = GROUPS.get(name) or ((name,) if name in lerobot_metaworld.TASK_DESCRIPTIONS else None)
        if found is None:
            known = ", ".join(sorted(lerobot_metaworld.TASK_DESCRIPTIONS))
            raise ValueError(f"unknown Meta-World task {item!r}: use a group ({', '.join(GROUPS)}) or one of {known}")
        tasks += [t for t in found if t not in tasks]
    if not tasks:
        raise ValueError(f"no Meta-World task in {spec!r}: name one, or a group ({', '.join(GROUPS)})")
    return tasks


def environment_state(raw: np.ndarray) -> np.ndarray:
    """What the policy needs beyond the hand: the objects, the goal, and the two errors an expert steers by.

    metaworld's 39-number observation is hand (3), gripper (1), object 1 position and quaternion (7),
    object 2 (7), the previous frame's 18 and the goal (3)."""
    raw = np.asarray(raw, dtype=np.float64)
    hand, obj, quat, obj2, goal = raw[0:3], raw[4:7], raw[7:11], raw[11:14], raw[36:39]
    return np.concatenate([obj, quat, obj2, goal, obj - hand, goal - obj]).astype(np.float32)


class MetaWorldTask(lerobot_metaworld.MetaworldEnv):
    """LeRobot's Meta-World env with small fast frames, the object state and an episode length."""

    def __init__(self, task: str, image_size: int = 64, max_steps: int = MAX_STEPS, **kwargs: Any) -> None:
        super().__init__(task=task, obs_type="pixels_agent_pos", **kwargs)
        self.image_size = image_size
        self._max_episode_steps = max_steps
        self._raw: np.ndarray | None = None
        self._steps = 0
        self.observation_space = gym.spaces.Dict(
            {
                "pixels": gym.spaces.Dict({CAMERA: gym.spaces.Box(0, 255, (image_size, image_size, 3), np.uint8)}),
                "agent_pos": gym.spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float32),
                "environment_state": gym.spaces.Box(-np.inf, np.inf, (ENV_STATE_DIM,), np.float32),
            }
        )

    def _ensure_env(self) -> None:
        fresh = self._env is None
        super()._ensure_env()
        if fresh:
            from .so101 import fast_rendering

            fast_rendering(self._env.model)
            renderer = self._env.mujoco_renderer
            renderer.width = renderer.height = self.image_size

    def _format_raw_obs(self, raw_obs: np.ndarray) -> dict[str, Any]:
        self._raw = np.asarray(raw_obs)
        obs = super()._format_raw_obs(raw_obs)
        return {
            "pixels": {CAMERA: obs["pixels"]},
            "agent_pos": np.asarray(raw_obs[:STATE_DIM], np.float32),
            "environment_state": environment_state(raw_obs),
        }

    def reset(self, seed: int | None = None, **kwargs: Any) -> tuple[dict[str, Any], dict[str, Any]]:
        self._steps = 0
        return super().reset(seed=seed, **kwargs)

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        self._steps += 1
        obs, reward, terminated, truncated, info = super().step(np.asarray(action, dtype=np.float32))
        if terminated:
            self._steps = 0  # LeRobot's step has reset the env
        return obs, float(reward), terminated, truncated or self._steps >= self._max_episode_steps, info

    def expert_label(self) -> np.ndarray:
        """metaworld's scripted policy for this task, on the current state (however the episode got here)."""
        if self._raw is None:
            raise RuntimeError("reset the env before asking for the expert's label")
        return np.clip(self.expert_policy.get_action(self._raw), -1.0, 1.0).astype(np.float32)


def make_metaworld_env(task: str = "reach-v3", image_size: int = 64, max_steps: int = MAX_STEPS) -> MetaWorldTask:
    (name,) = resolve_tasks(task)
    return MetaWorldTask(name, image_size=image_size, max_steps=max_steps)


class TaskCycle:
    """One env per task; seed ``first_seed + i`` runs task ``i % n``, so a recording's seeds cover every task
    evenly and no two episodes share a seed."""

    def __init__(self, tasks: str | Sequence[str], first_seed: int, **env_kwargs: Any) -> None:
        self.tasks = resolve_tasks(tasks)
        self.first_seed = first_seed
        self._envs = {task: MetaWorldTask(task, **env_kwargs) for task in self.tasks}

    def seeds(self, episodes_per_task: int) -> range:
        return range(self.first_seed, self.first_seed + episodes_per_task * len(self.tasks))

    def env_for(self, seed: int) -> MetaWorldTask:
        return self._envs[self.tasks[(seed - self.first_seed) % len(self.tasks)]]

    def close(self) -> None:
        for env in self._envs.values():
            env.close()


def collect_metaworld_episode(seed: int, env: MetaWorldTask) -> Episode:
    """metaworld's expert from reset ``seed`` until it succeeds or the episode ends."""
    return expert_episode(env, seed)
