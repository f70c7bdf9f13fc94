"""The simulated tasks by name: how to make one, demonstrate it, and name what it records.

``pdvla sim record``, ``dagger`` and ``eval`` look a task up here; each task's module is imported only
when it is chosen, since each needs its own simulator package.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

__all__ = ["ENVS", "SimEnv", "sim_env"]


@dataclass(frozen=True)
class SimEnv:
    """How to make, demonstrate and name one simulated task."""

    name: str
    repo_id: str
    fps: int
    robot_type: str
    make: Callable[..., Any]
    collect: Callable[..., Any]


def _so101() -> SimEnv:
    from . import so101

    return SimEnv("so101", "pdvla/so101_pick_place", 10, "so101", so101.make_so101_env, so101.collect_so101_episode)


def _aloha() -> SimEnv:
    from . import aloha

    return SimEnv("aloha", "pdvla/aloha_transfer_cube", 50, "aloha", aloha.make_aloha_env, aloha.collect_aloha_episode)


def _metaworld() -> SimEnv:
    from . import metaworld

    make, collect = metaworld.make_metaworld_env, metaworld.collect_metaworld_episode
    return SimEnv("metaworld", "pdvla/metaworld", 80, "sawyer", make, collect)


def _libero() -> SimEnv:
    from . import libero

    return SimEnv("libero", "pdvla/libero", 20, "panda", libero.make_libero_env, libero.collect_libero_episode)


ENVS: dict[str, Callable[[], SimEnv]] = {
    "so101": _so101, "aloha": _aloha, "metaworld": _metaworld, "libero": _libero,
}  # fmt: skip


def sim_env(name: str) -> SimEnv:
    if name not in ENVS:
        raise SystemExit(f"unknown env {name!r}: use one of {sorted(ENVS)}")
    return ENVS[name]()

