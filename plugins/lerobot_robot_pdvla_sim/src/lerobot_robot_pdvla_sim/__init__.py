"""LeRobot imports every installed ``lerobot_robot_*`` distribution; importing this one registers
``--robot.type=pdvla_sim`` (it lives in ``pdvla_generate.deploy``)."""

from pdvla_generate.deploy.config_sim_robot import PDVLASimRobotConfig
from pdvla_generate.deploy.sim_robot import PDVLASimRobot

__all__ = ["PDVLASimRobot", "PDVLASimRobotConfig"]
