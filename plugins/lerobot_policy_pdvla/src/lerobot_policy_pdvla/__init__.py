"""LeRobot imports every installed ``lerobot_policy_*`` distribution; importing this one registers
``--policy.type=pdvla`` and ``--env.type=so101_pdvla`` / ``aloha_pdvla`` (both live in ``pdvla_generate.lerobot``),
and with ``$PDVLA_PI0_FAST`` set (e.g. ``jacobi:horizon=16``) turns Jacobi decoding on for pi0_fast."""

import os

from pdvla_generate.lerobot import AlohaPDVLAEnv, PDVLAConfig, SO101PDVLAEnv

if os.environ.get("PDVLA_PI0_FAST"):
    from pdvla_generate.lerobot.pi0_fast import enable_from_environment

    enable_from_environment()

__all__ = ["AlohaPDVLAEnv", "PDVLAConfig", "SO101PDVLAEnv"]
