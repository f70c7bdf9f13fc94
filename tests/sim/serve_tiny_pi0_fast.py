"""``pdvla deploy serve`` for a reduced pi0_fast checkpoint (``save_tiny_pi0_fast``): LeRobot knows only the
300M and 2B PaliGemma sizes, so this process loads policies inside the checkpoint's reduced architecture.
Usage: python serve_tiny_pi0_fast.py CHECKPOINT [server arguments]. A full-size pi0_fast needs none of this."""

import sys
from pathlib import Path

from pdvla_generate.deploy.server import main
from pdvla_generate.lerobot.pi0_fast_tiny import tiny_architecture_of

if __name__ == "__main__":
    with tiny_architecture_of(Path(sys.argv[1])):
        main([f"--checkpoint_dir={Path(sys.argv[1]).parent}", *sys.argv[2:]])
