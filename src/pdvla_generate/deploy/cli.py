"""``pdvla deploy``: LeRobot's deployment tools with our sim robot and policies (needs ``.venv-sim``)."""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Sequence

from ..help_listing import listing

COMMANDS = {
    "serve": "LeRobot's async policy server, serving pdvla and pi0_fast too (binds 127.0.0.1)",
    "client": "LeRobot's robot client, with a latency record and reconnection after a server restart",
    "rollout": "lerobot-rollout, with a latency record in the sim robot's record_dir",
    "bench": "AR against Jacobi, sync rollout and the async pair, at the robot's real rate",
}


def main(argv: Sequence[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        print(f"usage: pdvla deploy <command> [options]\n\ncommands:\n{listing(COMMANDS)}",
              file=sys.stderr if argv and argv[0] not in ("-h", "--help") else sys.stdout)
        raise SystemExit(0 if not argv or argv[0] in ("-h", "--help") else 2)
    command, rest = argv[0], argv[1:]
    if importlib.util.find_spec("lerobot") is None:
        print(f"pdvla deploy {command} drives LeRobot's deployment tools and needs lerobot: create the simulation "
              "environment (bash scripts/sim_venv.sh) and run .venv-sim/bin/pdvla deploy ...", file=sys.stderr)
        raise SystemExit(2)
    if command == "serve":
        from .server import main as run
    elif command == "client":
        from .client import main as run
    elif command == "rollout":
        from .rollout import main as run
    else:
        from .bench import main as run
    code = run(rest)
    if code:
        raise SystemExit(code)
