"""The command tables' help text, shared by ``pdvla``, ``pdvla bench`` and ``pdvla deploy``.

It lives below every command module, so a subcommand's help never imports the top-level CLI above it.
"""

from __future__ import annotations

from collections.abc import Mapping

__all__ = ["listing"]


def listing(commands: Mapping[str, str], prefix: str = "") -> str:
    """One aligned line per command and what it does, for help texts."""
    width = max(len(prefix + name) for name in commands) + 2
    return "\n".join(f"  {prefix + name:{width}s}{what}" for name, what in commands.items())
