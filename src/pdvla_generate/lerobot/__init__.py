"""LeRobot integration: the ``pdvla`` policy type (config, modeling, processor modules by LeRobot's naming).

Importing this package registers ``PDVLAConfig`` and the env configs with LeRobot; the ``lerobot_policy_pdvla`` plugin
distribution (``plugins/lerobot_policy_pdvla``) imports it, so ``lerobot-train --policy.type=pdvla``
and ``lerobot-eval --policy.path=...`` find the policy after a pip install. Needs ``lerobot``.
"""

from .configuration_pdvla import PDVLAConfig
from .envs import AlohaPDVLAEnv, MetaWorldPDVLAEnv, SO101PDVLAEnv

__all__ = ["AlohaPDVLAEnv", "MetaWorldPDVLAEnv", "PDVLAConfig", "SO101PDVLAEnv"]
