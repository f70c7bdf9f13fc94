"""LeRobot env configs for the wrapped simulations: ``--env.type=so101_pdvla`` and ``aloha_pdvla``.

They differ from the stock ``so101`` config in what ``lerobot-eval`` needs to score a policy
honestly: ``info["is_success"]`` is set (the stock env only reports ``succeed``, which lerobot-eval
ignores and then counts every finished episode as a success), and the observation holds the camera
image *and* the block/goal state (the stock ``image_obs=True`` drops the latter).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

from ..sim import aloha, so101

__all__ = ["AlohaPDVLAEnv", "SO101PDVLAEnv"]


@EnvConfig.register_subclass("so101_pdvla")
@dataclass
class SO101PDVLAEnv(EnvConfig):
    """SO-101 pick-and-place with random block and goal, a front camera and an honest success flag."""

    task: str | None = "SO101PickPlace-v0"
    fps: int = 10
    episode_length: int = so101.MAX_STEPS
    image_size: int = 64
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(
        default_factory=lambda: {
            ACTION: ACTION,
            f"pixels/{so101.CAMERA}": f"{OBS_IMAGES}.{so101.CAMERA}",
            "agent_pos": OBS_STATE,
            "environment_state": OBS_ENV_STATE,
        }
    )

    def __post_init__(self) -> None:
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(4,)),
            f"pixels/{so101.CAMERA}": PolicyFeature(
                type=FeatureType.VISUAL, shape=(self.image_size, self.image_size, 3)
            ),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(so101.STATE_DIM,)),
            "environment_state": PolicyFeature(type=FeatureType.ENV, shape=(so101.ENV_STATE_DIM,)),
        }

    @property
    def package_name(self) -> str:
        return "pdvla_generate.sim.so101"

    @property
    def gym_id(self) -> str:
        return so101.WRAPPED_ENV_ID

    @property
    def gym_kwargs(self) -> dict[str, Any]:
        return {"image_size": self.image_size, "max_steps": self.episode_length}


@EnvConfig.register_subclass("aloha_pdvla")
@dataclass
class AlohaPDVLAEnv(EnvConfig):
    """ALOHA transfer-cube: top camera (resized), 14 joint positions, the cube position, success at reward 4."""

    task: str | None = "AlohaTransferCube-v0"
    fps: int = 50
    episode_length: int = aloha.EPISODE_STEPS
    image_height: int = 96
    image_width: int = 128
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(
        default_factory=lambda: {
            ACTION: ACTION,
            f"pixels/{aloha.CAMERA}": f"{OBS_IMAGES}.{aloha.CAMERA}",
            "agent_pos": OBS_STATE,
            "environment_state": OBS_ENV_STATE,
        }
    )

    def __post_init__(self) -> None:
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(14,)),
            f"pixels/{aloha.CAMERA}": PolicyFeature(
                type=FeatureType.VISUAL, shape=(self.image_height, self.image_width, 3)
            ),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(14,)),
            "environment_state": PolicyFeature(type=FeatureType.ENV, shape=(3,)),
        }

    @property
    def package_name(self) -> str:
        return "pdvla_generate.sim.aloha"

    @property
    def gym_id(self) -> str:
        return aloha.WRAPPED_ENV_ID

    @property
    def gym_kwargs(self) -> dict[str, Any]:
        return {"image_size": (self.image_height, self.image_width), "max_steps": self.episode_length}
