"""``pdvla`` command line: ``pdvla bench ...``, ``pdvla demo`` and ``pdvla sim ...`` (needs the robot extras)."""

from __future__ import annotations

import sys
from collections.abc import Sequence

COMMANDS = ("bench", "demo", "sim")


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        print(f"usage: pdvla {{{','.join(COMMANDS)}}} [options]   (pdvla <command> --help for its options)")
        return 0 if not argv or argv[0] in ("-h", "--help") else 2
    command, rest = argv[0], argv[1:]
    if command == "bench":
        from .bench import main as bench_main

        bench_main(rest)
    elif command == "sim":
        from .sim.cli import main as sim_main

        sim_main(rest)
    else:
        from .demo import main as demo_main

        demo_main(rest)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
