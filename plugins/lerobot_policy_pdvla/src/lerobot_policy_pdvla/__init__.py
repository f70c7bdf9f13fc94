"""LeRobot imports every installed ``lerobot_policy_*`` distribution; importing this one registers
``--policy.type=pdvla`` and ``--env.type=so101_pdvla`` / ``aloha_pdvla`` (both live in ``pdvla_generate.lerobot``)."""

from pdvla_generate.lerobot import AlohaPDVLAEnv, PDVLAConfig, SO101PDVLAEnv

__all__ = ["AlohaPDVLAEnv", "PDVLAConfig", "SO101PDVLAEnv"]
