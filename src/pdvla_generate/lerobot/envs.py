"""LeRobot env configs for the wrapped simulations: ``--env.type=so101_pdvla``, ``aloha_pdvla``, ``metaworld_pdvla``.

They differ from the stock configs in what ``lerobot-eval`` needs to score a policy honestly:
``info["is_success"]`` is set (the stock SO-101 env only reports ``succeed``, which lerobot-eval
ignores and then counts every finished episode as a success), and the observation holds the camera
image *and* the object state (the stock SO-101 ``image_obs=True`` drops the block and goal).
``metaworld_pdvla`` and ``libero_pdvla`` are LeRobot's own Meta-World and LIBERO envs and task handling
(``sim/metaworld.py`` and ``sim/libero.py`` say what they change: frames of the configured size, drawn
cheaply, the object state, the episode length).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import ModuleType
from typing import Any, ClassVar

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

from ..sim import aloha, so101

__all__ = ["AlohaPDVLAEnv", "LiberoPDVLAEnv", "MetaWorldPDVLAEnv", "SO101PDVLAEnv"]


@dataclass
class _WrappedEnv(EnvConfig):
    """Features of a ``sim.env.TaskEnv``: one camera, ``agent_pos``, ``environment_state``, the action."""

    sim: ClassVar[ModuleType]
    camera: ClassVar[str]
    dims: ClassVar[tuple[int, int, int]]  # action, agent_pos, environment_state
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def image_shape(self) -> tuple[int, int]:
        raise NotImplementedError

    def __post_init__(self) -> None:
        pixels = f"pixels/{self.camera}"
        action, state, env_state = self.dims
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(action,)),
            pixels: PolicyFeature(type=FeatureType.VISUAL, shape=(*self.image_shape(), 3)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(state,)),
            "environment_state": PolicyFeature(type=FeatureType.ENV, shape=(env_state,)),
        }
        self.features_map = {
            ACTION: ACTION,
            pixels: f"{OBS_IMAGES}.{self.camera}",
            "agent_pos": OBS_STATE,
            "environment_state": OBS_ENV_STATE,
        }

    @property
    def package_name(self) -> str:
        return self.sim.__name__

    @property
    def gym_id(self) -> str:
        return self.sim.WRAPPED_ENV_ID


@EnvConfig.register_subclass("so101_pdvla")
@dataclass
class SO101PDVLAEnv(_WrappedEnv):
    """SO-101 pick-and-place with random block and goal, a front camera and an honest success flag."""

    sim: ClassVar[ModuleType] = so101
    camera: ClassVar[str] = so101.CAMERA
    dims: ClassVar[tuple[int, int, int]] = (4, so101.STATE_DIM, so101.ENV_STATE_DIM)
    task: str | None = "SO101PickPlace-v0"
    fps: int = 10
    episode_length: int = so101.MAX_STEPS
    image_size: int = 64

    def image_shape(self) -> tuple[int, int]:
        return (self.image_size, self.image_size)

    @property
    def gym_kwargs(self) -> dict[str, Any]:
        return {"image_size": self.image_size, "max_steps": self.episode_length}


@EnvConfig.register_subclass("aloha_pdvla")
@dataclass
class AlohaPDVLAEnv(_WrappedEnv):
    """ALOHA transfer-cube: top camera (resized), 14 joint positions, the cube position, success at reward 4."""

    sim: ClassVar[ModuleType] = aloha
    camera: ClassVar[str] = aloha.CAMERA
    dims: ClassVar[tuple[int, int, int]] = (14, 14, 3)
    task: str | None = "AlohaTransferCube-v0"
    fps: int = 50
    episode_length: int = aloha.EPISODE_STEPS
    image_height: int = 96
    image_width: int = 128

    def image_shape(self) -> tuple[int, int]:
        return (self.image_height, self.image_width)

    @property
    def gym_kwargs(self) -> dict[str, Any]:
        return {"image_size": self.image_shape(), "max_steps": self.episode_length}


@EnvConfig.register_subclass("metaworld_pdvla")
@dataclass
class MetaWorldPDVLAEnv(_WrappedEnv):
    """Meta-World v3 through LeRobot's ``MetaworldEnv``: ``task`` is tasks or groups (``mt10``, ``easy``,
    ``reach-v3``), comma-separated, each scored as its own task as ``--env.type=metaworld`` does."""

    camera: ClassVar[str] = "top"  # LeRobot's name for metaworld's corner2 view
    dims: ClassVar[tuple[int, int, int]] = (4, 4, 19)  # sim.metaworld's action, STATE_DIM, ENV_STATE_DIM
    task: str | None = "mt10"
    fps: int = 80
    episode_length: int = 200
    image_size: int = 64
    multitask_eval: bool = True

    def image_shape(self) -> tuple[int, int]:
        return (self.image_size, self.image_size)

    @property
    def package_name(self) -> str:
        return "pdvla_generate.sim.metaworld"

    @property
    def gym_id(self) -> str:
        return f"metaworld/{self.task}"

    @property
    def gym_kwargs(self) -> dict[str, Any]:
        return {"image_size": self.image_size, "max_steps": self.episode_length}

    def create_envs(self, n_envs: int, use_async_envs: bool = False) -> dict[str, dict[int, Any]]:
        """``{task: {0: vector env}}``, one entry per task, the shape LeRobot's evaluator scores per task."""
        import gymnasium as gym

        from ..sim.metaworld import MetaWorldTask, resolve_tasks

        vector = gym.vector.AsyncVectorEnv if use_async_envs and n_envs > 1 else gym.vector.SyncVectorEnv
        kwargs = self.gym_kwargs
        return {
            task: {0: vector([lambda t=task: MetaWorldTask(t, **kwargs) for _ in range(n_envs)])}
            for task in resolve_tasks(self.task or "")
        }


@EnvConfig.register_subclass("libero_pdvla")
@dataclass
class LiberoPDVLAEnv(_WrappedEnv):
    """LIBERO through LeRobot's ``LiberoEnv``: ``task`` is a suite (``libero_object``), ``task_ids`` a subset;
    episode k of a task starts from LIBERO's init state k, as with ``--env.type=libero``; scored per task."""

    camera: ClassVar[str] = "image"  # LeRobot's name for LIBERO's agentview camera
    dims: ClassVar[tuple[int, int, int]] = (7, 8, 16)  # sim.libero's action, STATE_DIM, ENV_STATE_DIM
    task: str | None = "libero_object"
    task_ids: list[int] | None = None
    fps: int = 20
    episode_length: int = 220
    image_size: int = 64

    def image_shape(self) -> tuple[int, int]:
        return (self.image_size, self.image_size)

    @property
    def package_name(self) -> str:
        return "pdvla_generate.sim.libero"

    @property
    def gym_id(self) -> str:
        return f"libero/{self.task}"

    @property
    def gym_kwargs(self) -> dict[str, Any]:
        return {"image_size": self.image_size, "max_steps": self.episode_length}

    def create_envs(self, n_envs: int, use_async_envs: bool = False) -> dict[str, dict[int, Any]]:
        """``{suite: {task_id: vector env}}``; sub-env j of n starts from init states j, j + n, ..."""
        import gymnasium as gym

        from ..sim.libero import LiberoTask, resolve_libero_tasks

        suite, ids = resolve_libero_tasks(self.task or "", self.task_ids)
        vector = gym.vector.AsyncVectorEnv if use_async_envs and n_envs > 1 else gym.vector.SyncVectorEnv
        kwargs = {**self.gym_kwargs, "n_envs": n_envs}

        def make(task_id: int, j: int) -> Any:
            return LiberoTask(suite, task_id, self.task or "", episode_index=j, **kwargs)

        return {self.task or "": {t: vector([lambda t=t, j=j: make(t, j) for j in range(n_envs)]) for t in ids}}
