"""``--robot.type=pdvla_sim``: our MuJoCo tasks behind LeRobot's ``Robot`` interface.

LeRobot's deployment tools (``lerobot-rollout``, the async ``robot_client``) drive a ``Robot``, not a gym
env. Registering this config is what makes ``--robot.type=pdvla_sim`` parse; LeRobot then builds
:class:`~pdvla_generate.deploy.sim_robot.PDVLASimRobot` (the config's name without ``Config``, looked up
next to the config's module). The ``lerobot_robot_pdvla_sim`` plugin imports this module, since LeRobot
imports every installed ``lerobot_robot_*`` distribution at start-up.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from lerobot.robots.config import RobotConfig

from .sim_specs import SIM_SPECS

__all__ = ["PDVLASimRobotConfig"]


@RobotConfig.register_subclass("pdvla_sim")
@dataclass
class PDVLASimRobotConfig(RobotConfig):
    """One simulated robot, running ``episodes`` episodes with seeds ``seed``, ``seed + 1``, ...

    ``realtime`` paces the simulation by the wall clock at the task's control rate (SO-101 10 Hz, ALOHA 50 Hz):
    a control tick that passes without an action holds the robot still and is counted as a stall, as a real arm
    would wait. ``realtime=false`` steps once per action, as fast as the caller goes (tests). Each finished
    episode is added to ``record_dir/episodes.json`` (rewritten atomically), with a digest of the actions it
    applied: two runs that drove the robot alike have the same digest. ``resume`` keeps the episodes a killed
    run left there and starts at the seed after them (the episode it was killed in runs again from its start).
    When ``stop_when_done``, the robot asks its own process to stop (SIGINT, as Ctrl-C would) after the last
    episode, so ``lerobot-rollout`` and ``robot_client`` exit cleanly. The camera renders in its own process
    (``camera.py``) when ``camera_process``, as a real camera runs beside the control loop, and an observation
    holds its newest finished frame (``fresh_frames``: the frame of the newest state, waiting for it; inline
    rendering always shows the newest state). On this CPU a SO-101 frame takes ~90 ms, nearly a whole 10 Hz
    tick, so waiting for fresh frames cannot keep the rate.
    """

    sim: str = "so101"
    seed: int = 0
    episodes: int = 1
    episode_ticks: int = 0  # end each episode after this many ticks (0: the task's own limit); short test runs
    realtime: bool = True
    record_dir: Path | None = None
    stop_when_done: bool = True
    camera_process: bool | None = None  # render in a camera process (default: when realtime) or inline
    fresh_frames: bool = False  # with the camera process: wait for the newest state's frame
    resume: bool = False  # keep the episodes already in record_dir/episodes.json and go on at the next seed

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.sim not in SIM_SPECS:
            raise ValueError(f"--robot.sim={self.sim!r} is not a simulated task here; choose one of {tuple(SIM_SPECS)}")
        if self.episode_ticks < 0:
            raise ValueError(f"--robot.episode_ticks must be >= 0 (0 keeps the task's limit), got {self.episode_ticks}")
        if self.episodes < 0:
            raise ValueError(f"--robot.episodes must be >= 0 (0 runs until stopped), got {self.episodes}")
