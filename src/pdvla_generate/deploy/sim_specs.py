"""What differs between the simulated robots (``--robot.sim``): the env, its control rate, the names of its
state and action values and the hold action. The one table the robot, its camera process, its config and
the deployment benchmark read; each task's simulator is imported only when its spec is built.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["SIM_SPECS", "SimSpec"]


@dataclass(frozen=True)
class SimSpec:
    """What differs between the simulated tasks: the env, its rate, names and the hold action."""

    make_env: Callable[[], Any]
    fps: int
    camera: str
    image_shape: tuple[int, int]
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    velocity_dims: tuple[int, ...] = field(default=())  # held at 0 on a stall; the rest keep their last value

    def hold(self, last: np.ndarray) -> np.ndarray:
        held = last.copy()
        held[list(self.velocity_dims)] = 0.0
        return held


def _so101() -> SimSpec:
    from ..sim import so101

    names = [f"agent_pos_{i:02d}.pos" for i in range(so101.STATE_DIM)]
    names += [f"environment_state_{i:02d}.pos" for i in range(so101.ENV_STATE_DIM)]
    return SimSpec(
        make_env=lambda: so101.make_so101_env(image_size=64),
        fps=10,
        camera=so101.CAMERA,
        image_shape=(64, 64),
        state_names=tuple(names),
        action_names=("x.vel", "y.vel", "z.vel", "gripper.pos"),  # end-effector deltas and the jaw target
        velocity_dims=(0, 1, 2),
    )


def _aloha() -> SimSpec:
    from gym_aloha.constants import JOINTS

    from ..sim import aloha

    joints = [f"{name}.pos" for name in JOINTS]  # left arm then right arm, six joints and the gripper each
    names = joints + [f"cube_{axis}.pos" for axis in "xyz"]
    return SimSpec(
        make_env=lambda: aloha.make_aloha_env(image_size=(96, 128)),
        fps=50,
        camera=aloha.CAMERA,
        image_shape=(96, 128),
        state_names=tuple(names),
        action_names=tuple(joints),
    )


SIM_SPECS: dict[str, Callable[[], SimSpec]] = {"so101": _so101, "aloha": _aloha}
