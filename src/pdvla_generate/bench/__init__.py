"""Benchmarks, each measuring AR and its alternatives in the same run and reporting ratios.

- ``pdvla bench`` (:mod:`.vla`): the trained VLA on observations replayed from a recorded dataset,
  AR against Jacobi (each horizon and init), prompt-lookup and assisted generation;
- ``pdvla bench scaling`` (:mod:`.scaling`): the cost of one pass per block size, and a 7B projection;
- ``pdvla bench model`` (:mod:`.generic`): any causal LM folder or tiny built-in model on synthetic prompts.
"""

from __future__ import annotations

from collections.abc import Sequence

from .machine import machine_info

__all__ = ["SUBCOMMANDS", "machine_info", "main"]

SUBCOMMANDS = ("vla", "scaling", "model", "pi0_fast")


def main(argv: Sequence[str] | None = None) -> object:
    """``pdvla bench [vla|scaling|model] [options]``; without a subcommand, the VLA benchmark."""
    argv = list(argv or [])
    command = argv.pop(0) if argv and argv[0] in SUBCOMMANDS else "vla"
    if command == "scaling":
        from .scaling import main as run
    elif command == "model":
        from .generic import main as run
    elif command == "pi0_fast":
        from .pi0_fast import main as run
    else:
        from .vla import main as run
    return run(argv)
