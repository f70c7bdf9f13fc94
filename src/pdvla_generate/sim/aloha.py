"""Scripted expert for ALOHA transfer-cube (gym_aloha's ``AlohaTransferCube-v0``), fully offline.

gym_aloha ships the bimanual tasks but no scripted policy. This expert follows the idea of the ACT
paper's scripted policies: each gripper follows time-stamped waypoints computed from the cube
position alone. The right gripper, pitched 60 degrees down and turned along the arm, descends on
the cube, closes, and carries it to ``MEET_POINT`` above the table centre; the left gripper, rolled
90 degrees so that its fingers close vertically, comes in from the side and closes on it; the right
one opens and backs away, and the left holds the cube in the air to the end.

The waypoints are poses of the two mocap bodies of the end-effector model
(``bimanual_viperx_end_effector_transfer_cube.xml``), welded to the gripper links; stepping that
physics turns them into joint angles. Those joint angles, with the commanded normalized gripper
openings, are the actions replayed in the joint-space gym env, which is what a policy learns from
and is scored in. Two fixes make the stock welds usable on MuJoCo 3.x:

* their ``solimp`` of ``.25 .25 0.001`` is far too soft (the gripper sags and lags centimetres
  behind the mocap); ``eq_solimp[:, :3] = [0.9, 0.95, 0.001]`` makes them stiff;
* with no ``relpose`` in the XML, MuJoCo takes the weld offset from ``qpos0``, which leaves each
  gripper 13.5 cm behind its mocap; the offset is zeroed, so a waypoint *is* the gripper-link pose.

A third fix keeps the demonstrations learnable: a spring on the right wrist's two roll joints
(``WRIST_SPRING``) so that every demonstration uses the same one of their equivalent postures.

What the tuning found: segments are eased in and out (a jerk at lift-off lets the cube slip in the
fingers), the arm lifts only ~30 steps after the close command (the fingers lag it), and the right
gripper's heading follows its waist at the pick (a fixed heading drives the wrist into a flipped,
joint-limited configuration for cubes off the arm's axis). ``HELD_POINT`` is where the cube sits in
the right gripper after the lift, measured between the end-effector and the joint-space physics
(the cube slips ~1 cm more in the former), so the left fingers close on it centred.

The joint env's reset samples the cube pose from the reset seed (``gym_aloha.utils.sample_box_pose``)
and the expert uses the same function, so ``seed`` alone fixes the cube, the expert and the replay.
Rendering dominates the cost on a CPU: the stock observation renders three 480x640 cameras every
step; ``make_aloha_env`` renders only the top one (or none), with shadows and multisampling off.
"""

from __future__ import annotations

import os
from functools import partial
from typing import Any

import numpy as np

from .episodes import ACTION, ENV_STATE, IMAGE_PREFIX, STATE, Episode

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402

from .env import TaskEnv  # noqa: E402

__all__ = [
    "AlohaTransfer",
    "CAMERA",
    "ENV_ID",
    "EPISODE_STEPS",
    "TASK",
    "collect_aloha_episode",
    "cube_pose",
    "cube_position",
    "expert_joint_trajectory",
    "interpolate_waypoints",
    "make_aloha_env",
    "mocap_trajectory",
    "transfer_waypoints",
]

ENV_ID = "gym_aloha/AlohaTransferCube-v0"
WRAPPED_ENV_ID = "pdvla_generate/AlohaTransferCube-v0"  # the wrapper, for LeRobot's env factory
TASK = "transfer the cube from the right arm to the left arm"
CAMERA = "top"
MAX_REWARD = 4  # the left gripper touches the cube and the cube is off the table
EPISODE_STEPS = 300  # 6 s at 50 Hz, the gym id's time limit
NATIVE_IMAGE_SIZE = (480, 640)  # the env's own camera resolution, area-resized down to ``image_size``

WELD_SOLIMP = (0.9, 0.95, 0.001)
# The right wrist's forearm roll and wrist rotate are redundant while the wrist angle is near zero,
# which it is on the way down: unconstrained, the welded arm drifts into one of three equivalent
# postures (rolls ~0, or ~+-3.1 rad against each other), 13 of 40 seeds flipped. Behaviour cloning
# cannot pick a branch that numerical drift picked, so a weak spring (N m / rad) pulls both joints
# to zero; the weld still sets the pose (100/100 seeds succeed, |roll| < 0.21 rad).
WRIST_SPRING = {"vx300s_right/forearm_roll": 10.0, "vx300s_right/wrist_rotate": 10.0}
GRIP_POINT = np.array([0.125, 0.0, 0.0])  # between the finger pads, in the gripper-link frame
HELD_POINT = np.array([0.133, 0.0, -0.008])  # the lifted cube's centre in the right gripper-link frame
MEET_POINT = np.array([0.0, 0.5, 0.25])  # the cube's centre at the handover
GRASP_HEIGHT = 0.025  # grip-point height at the pick: the cube's centre is at 0.02, the fingertips clear the table
RIGHT_BASE = np.array([0.469, 0.5])  # (x, y) of the right arm's waist axis
PICK_TILT = np.deg2rad(60.0)  # pitch of the right gripper below horizontal

# Gripper-link poses (x, y, z, qw, qx, qy, qz) at gym_aloha's START_ARM_POSE; the right arm is the
# left one turned half a turn about the vertical through the table centre.
START_LEFT = np.array([-0.31718881, 0.5, 0.29525084, np.cos(0.05), 0.0, -np.sin(0.05), 0.0])
START_RIGHT = np.array([0.31718881, 0.5, 0.29525084, 0.0, np.sin(0.05), 0.0, np.cos(0.05)])


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of quaternions ``(w, x, y, z)``."""
    w1, v1, w2, v2 = a[0], a[1:], b[0], b[1:]
    return np.concatenate([[w1 * w2 - v1 @ v2], w1 * v2 + w2 * v1 + np.cross(v1, v2)])


def _quat_about(axis: tuple[float, float, float], angle: float) -> np.ndarray:
    """Rotation by ``angle`` radians about a unit ``axis``."""
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * np.asarray(axis, float)])


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Vector ``v`` rotated by the unit quaternion ``q``."""
    conjugate = q * np.array([1.0, -1.0, -1.0, -1.0])
    return _quat_mul(_quat_mul(q, np.concatenate([[0.0], v])), conjugate)[1:]


def _slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Row-wise spherical interpolation between unit quaternions ``[N, 4]`` at fractions ``s`` ``[N]``."""
    dot = np.sum(q0 * q1, -1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)  # the short way round
    theta = np.arccos(np.clip(np.abs(dot), 0.0, 1.0))
    sin = np.sin(theta)
    near = sin < 1e-6  # (almost) the same rotation: plain lerp
    safe = np.where(near, 1.0, sin)
    s = np.asarray(s, float)[:, None]
    w0 = np.where(near, 1 - s, np.sin((1 - s) * theta) / safe)
    w1 = np.where(near, s, np.sin(s * theta) / safe)
    return w0 * q0 + w1 * q1


def interpolate_waypoints(waypoints: np.ndarray, num_steps: int) -> np.ndarray:
    """Per-step poses ``[num_steps, 8]`` ``(x, y, z, qw, qx, qy, qz, gripper)`` from waypoint rows.

    Rows are ``(step, x, y, z, qw, qx, qy, qz, gripper)`` with strictly increasing steps, the first
    at 0 (at least two). Each segment is eased in and out (cosine time scaling: zero velocity at
    every waypoint); position and gripper move linearly in the eased time, orientation by slerp.
    The last waypoint is held up to ``num_steps``.
    """
    times = waypoints[:, 0]
    steps = np.arange(num_steps, dtype=float)
    k = np.clip(np.searchsorted(times, steps, side="right") - 1, 0, len(times) - 2)
    u = np.clip((steps - times[k]) / (times[k + 1] - times[k]), 0.0, 1.0)
    s = (1 - np.cos(np.pi * u)) / 2
    a, b = waypoints[k], waypoints[k + 1]
    lerp = a + s[:, None] * (b - a)
    return np.concatenate([lerp[:, 1:4], _slerp(a[:, 4:8], b[:, 4:8], s), lerp[:, 8:9]], 1)


def _row(step: int, point: np.ndarray, quat: np.ndarray, gripper: float, offset: np.ndarray = GRIP_POINT) -> np.ndarray:
    """Waypoint row putting the gripper-frame point ``offset`` at world ``point``, orientation ``quat``."""
    link = np.asarray(point, float) - _rotate(quat, offset)
    return np.concatenate([[step], link, quat, [gripper]])


def transfer_waypoints(cube_xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Waypoint rows ``(step, x, y, z, qw, qx, qy, qz, gripper)`` of the left and right gripper links.

    ``cube_xyz``: the cube's position (only x, y are used: it rests on the table). Gripper 1 is
    open, 0 closed (gym_aloha's normalization).
    """
    cube = np.array([cube_xyz[0], cube_xyz[1], GRASP_HEIGHT])
    heading = np.arctan2(cube[1] - RIGHT_BASE[1], cube[0] - RIGHT_BASE[0])
    pick = _quat_mul(_quat_about((0, 0, 1), heading), _quat_about((0, 1, 0), PICK_TILT))
    carry = _quat_mul(_quat_about((0, 0, 1), np.pi), _quat_about((0, 1, 0), PICK_TILT))
    take = _quat_about((1, 0, 0), np.pi / 2)
    up, aside = np.array([0.0, 0.0, 1.0]), np.array([0.1, 0.0, 0.0])
    right = [
        np.concatenate([[0], START_RIGHT, [0.0]]),
        _row(50, cube + 0.08 * up, pick, 1.0),  # above the cube, open
        _row(80, cube, pick, 1.0),  # around it
        _row(95, cube, pick, 0.0),  # close ...
        _row(125, cube, pick, 0.0),  # ... and wait: the fingers lag the command by ~20 steps
        _row(170, MEET_POINT, carry, 0.0, HELD_POINT),  # lift and carry to the handover
        _row(225, MEET_POINT, carry, 0.0, HELD_POINT),  # hold while the left one takes it
        _row(240, MEET_POINT, carry, 1.0, HELD_POINT),  # let go
        _row(275, MEET_POINT + aside + 0.05 * up, carry, 1.0, HELD_POINT),  # back away
    ]
    left = [
        np.concatenate([[0], START_LEFT, [0.0]]),
        _row(130, MEET_POINT - aside, take, 1.0),  # beside the handover point, open
        _row(175, MEET_POINT - aside, take, 1.0),  # wait for the cube
        _row(200, MEET_POINT, take, 1.0),  # around it
        _row(215, MEET_POINT, take, 0.0),  # close
        _row(275, MEET_POINT - 0.3 * aside, take, 0.0),  # pull it out of the open right gripper
    ]
    return np.stack(left), np.stack(right)


def mocap_trajectory(cube_xyz: np.ndarray, num_steps: int = EPISODE_STEPS) -> np.ndarray:
    """End-effector actions ``[num_steps, 16]``: left then right ``(x, y, z, qw, qx, qy, qz, gripper)``."""
    left, right = transfer_waypoints(cube_xyz)
    return np.concatenate([interpolate_waypoints(left, num_steps), interpolate_waypoints(right, num_steps)], 1)


def cube_pose(seed: int) -> np.ndarray:
    """Cube pose ``(x, y, z, qw, qx, qy, qz)`` that the joint env's ``reset(seed=seed)`` places."""
    from gym_aloha.utils import sample_box_pose

    return sample_box_pose(seed)


def _fast_rendering(physics: Any) -> None:
    """Shadows and multisampling off (8-12x faster frames in Mesa); before the first render."""
    physics.model.vis.quality.shadowsize = 0
    physics.model.vis.quality.offsamples = 0


def expert_joint_trajectory(cube: np.ndarray, num_steps: int = EPISODE_STEPS) -> np.ndarray:
    """Joint-space actions ``[num_steps, 14]`` (float32) of the expert for a cube pose ``(x, y, z, qw, qx, qy, qz)``.

    Runs the waypoints in the end-effector physics. Row ``t`` holds the arm joint angles reached
    after end-effector step ``t`` and the commanded normalized gripper openings: the measured
    openings stay wide on the cube, and as targets they would not squeeze it.
    """
    from dm_control import mujoco
    from gym_aloha.constants import ASSETS_DIR, DT
    from gym_aloha.tasks.sim_end_effector import TransferCubeEndEffectorTask

    physics = mujoco.Physics.from_xml_path(str(ASSETS_DIR / "bimanual_viperx_end_effector_transfer_cube.xml"))
    physics.model.eq_solimp[:, :3] = WELD_SOLIMP
    physics.model.eq_data[:, 3:10] = [0, 0, 0, 1, 0, 0, 0]  # no offset between mocap and gripper link
    for name, stiffness in WRIST_SPRING.items():
        joint = physics.model.name2id(name, "joint")
        physics.model.jnt_stiffness[joint] = stiffness
        physics.model.qpos_spring[physics.model.jnt_qposadr[joint]] = 0.0
    task = TransferCubeEndEffectorTask()
    with physics.reset_context():
        task.initialize_robots(physics)
        physics.named.data.qpos["red_box_joint"] = cube
    substeps = round(DT / physics.timestep())
    mocap = mocap_trajectory(np.asarray(cube)[:3], num_steps)
    joints = np.empty((num_steps, 14))
    for t, action in enumerate(mocap):
        task.before_step(action, physics)
        physics.step(substeps)
        joints[t] = task.get_qpos(physics)
    joints[:, 6], joints[:, 13] = mocap[:, 7], mocap[:, 15]
    return joints.astype(np.float32)


def _state_only(task: Any, physics: Any, image_size: tuple[int, int]) -> dict[str, Any]:
    """Stand-in for the task's observation: joint state and a blank frame (``AlohaTransfer`` renders)."""
    return {
        "qpos": task.get_qpos(physics),
        "qvel": task.get_qvel(physics),
        "env_state": task.get_env_state(physics),
        "images": {CAMERA: np.zeros((*image_size, 3), np.uint8)},
    }


class AlohaTransfer(TaskEnv):
    """``AlohaTransferCube-v0`` under the ``TaskEnv`` protocol: ``pixels/top`` (on request), ``agent_pos``
    (the 14 joint positions) and ``environment_state`` (the cube's position); success at the max reward."""

    task = TASK

    def __init__(self, env: Any, image_size: tuple[int, int] = (96, 128)) -> None:
        super().__init__(env)
        self.image_size = tuple(image_size)
        self.physics = env.unwrapped._env.physics
        _fast_rendering(self.physics)
        dm_env = env.unwrapped._env
        dm_env.task.get_observation = partial(_state_only, dm_env.task, image_size=self.image_size)
        self._cube: np.ndarray | None = None
        self._plan: np.ndarray | None = None
        self._step = 0
        self.observation_space = gym.spaces.Dict(
            {
                "pixels": gym.spaces.Dict({CAMERA: gym.spaces.Box(0, 255, (*self.image_size, 3), np.uint8)}),
                "agent_pos": gym.spaces.Box(-np.inf, np.inf, (14,), np.float64),
                "environment_state": gym.spaces.Box(-np.inf, np.inf, (3,), np.float32),
            }
        )

    def render_camera(self) -> np.ndarray:
        """The top camera at 480x640 (shadows and multisampling off), area-resized to ``image_size``."""
        import cv2

        image = self.physics.render(height=NATIVE_IMAGE_SIZE[0], width=NATIVE_IMAGE_SIZE[1], camera_id=CAMERA)
        return cv2.resize(image, self.image_size[::-1], interpolation=cv2.INTER_AREA)

    def scene_state(self) -> np.ndarray:
        return self.physics.data.qpos.copy()

    def render_scene(self, state: np.ndarray) -> np.ndarray:
        self.physics.data.qpos[:] = state
        self.physics.forward()
        return self.render_camera()

    def observe(self, render: bool = True) -> dict[str, Any]:
        task = self.env.unwrapped._env.task
        obs: dict[str, Any] = {"agent_pos": task.get_qpos(self.physics), "environment_state": cube_position(self)}
        if render:
            obs["pixels"] = {CAMERA: self.render_camera()}
        return obs

    def is_success(self, reward: float, info: dict[str, Any]) -> bool:
        return reward >= MAX_REWARD

    def expert_label(self) -> np.ndarray:
        """The expert's action for the current step of this episode (its plan for the reset cube).

        The expert is a time-indexed plan, so the label of any state is the plan's target for the
        step the episode is at: a policy that lags or strays is pulled back onto the expert's
        schedule (DAgger's labels). It is planned once per episode, on first use.
        """
        if self._cube is None:
            raise RuntimeError("reset the env before asking for the expert's label")
        if self._plan is None:
            self._plan = expert_joint_trajectory(self._cube)
        return self._plan[min(self._step, len(self._plan) - 1)]

    def step(self, action: np.ndarray, render: bool = True) -> tuple[dict, float, bool, bool, dict]:
        self._step += 1
        return super().step(action, render)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        """``env.reset(seed=seed)``, raising if the cube is not at ``cube_pose(seed)``."""
        obs, info = super().reset(seed=seed, options=options)
        if seed is not None and not np.allclose(cube_position(self), cube_pose(seed)[:3], atol=1e-6):
            raise RuntimeError("gym_aloha's reset no longer places the cube at sample_box_pose(seed)")
        placed = self.physics.named.data.qpos["red_box_joint"]  # x y z qw qx qy qz
        self._cube = np.asarray(cube_pose(seed) if seed is not None else placed, dtype=np.float64)  # as recorded
        self._plan, self._step = None, 0
        return obs, info


def make_aloha_env(image_size: tuple[int, int] = (96, 128), max_steps: int = EPISODE_STEPS) -> AlohaTransfer:
    """The wrapped transfer-cube env. Physics, actions and reward are the stock ones; ``reset(seed=seed)``
    places the cube at ``cube_pose(seed)``, so an evaluation sees the cube the expert was given."""
    import gym_aloha  # noqa: F401  (registers the gym ids)

    height, width = image_size
    env = gym.make(
        ENV_ID, obs_type="pixels_agent_pos", observation_height=height, observation_width=width,
        max_episode_steps=max_steps,
    )  # fmt: skip
    return AlohaTransfer(env, image_size)


def cube_position(env: Any) -> np.ndarray:
    """The cube's current position ``(x, y, z)`` in the env's physics, float32."""
    return env.unwrapped._env.physics.named.data.qpos["red_box_joint"][:3].astype(np.float32)


def collect_aloha_episode(seed: int, image_size: tuple[int, int] = (96, 128), render: bool = True) -> Episode:
    """One expert demonstration for reset ``seed``, replayed in the joint-space env.

    Each frame holds the observation before a step and the action taken. The whole expert
    trajectory is replayed, past the step where the env first reports success (it terminates
    there), so every episode has ``EPISODE_STEPS`` frames and shows the complete handover.
    ``success``: the reward reached its maximum at some step.
    """
    actions = expert_joint_trajectory(cube_pose(seed))
    env = make_aloha_env(image_size)
    try:
        obs, _ = env.reset(seed=seed)
        episode = Episode(TASK, seed)
        for action in actions:
            frame = {STATE: obs["agent_pos"].astype(np.float32), ENV_STATE: obs["environment_state"], ACTION: action}
            if render:
                frame[IMAGE_PREFIX + CAMERA] = obs["pixels"][CAMERA]
            episode.frames.append(frame)
            obs, _, _, _, info = env.step(action, render=render)
            episode.success = episode.success or info["is_success"]
        return episode
    finally:
        env.close()


if WRAPPED_ENV_ID not in gym.registry:
    gym.register(WRAPPED_ENV_ID, entry_point=make_aloha_env)
