"""``pdvla`` command line: ``pdvla bench ...``, ``pdvla demo``, ``pdvla checkpoints``, ``pdvla sim ...`` and
``pdvla deploy ...`` (the last two need the robot extras)."""

from __future__ import annotations

import sys
from collections.abc import Sequence

from .help_listing import listing

COMMANDS = {
    "bench": "decoding-speed benchmarks (pdvla bench --help lists its subcommands)",
    "demo": "Jacobi against greedy generate on tiny built-in models, token for token",
    "checkpoints": "where the shipped checkpoints are installed",
    "sim": "LeRobot + MuJoCo: record, train, evaluate, the closed-loop demo (needs .venv-sim)",
    "deploy": "LeRobot's deployment tools: the sim robot, the policy server, the benchmark (needs .venv-sim)",
}


def usage() -> str:
    return (
        f"usage: pdvla <command> [options]   (pdvla <command> --help for its options)\n\ncommands:\n{listing(COMMANDS)}"
    )


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return 0
    command, rest = argv[0], argv[1:]
    if command not in COMMANDS:
        print(f"pdvla: unknown command {command!r}\n\n{usage()}", file=sys.stderr)
        return 2
    if command == "bench":
        from .bench import main as run
    elif command == "sim":
        from .sim.cli import main as run
    elif command == "deploy":
        from .deploy.cli import main as run
    elif command == "checkpoints":
        from .policies import main as run
    else:
        from .demo import main as run
    run(rest)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
