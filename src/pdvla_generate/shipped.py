"""The checkpoints shipped inside the package (package data), found the same way from a clone or a wheel.

In a clone they live in ``src/pdvla_generate/checkpoints`` (``checkpoints/`` at the repository root is
a link to it); a ``pip install`` puts them next to the code, so ``pdvla sim demo`` and ``pdvla bench``
run without the repository. ``pdvla checkpoints`` prints where they are.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = ["SHIPPED", "checkpoint_path", "display_path", "main"]

SHIPPED = {
    "so101_pdvla_dagger": "SO-101 pick-and-place, DAgger on the stateless labeller: the demo's policy (+ guess head)",
    "so101_pdvla": "SO-101 pick-and-place, behaviour cloning: the replay benchmark's policy",
    "so101_pdvla_distilled": "so101_pdvla after consistency distillation on its own Jacobi trajectories",
    "so101_pdvla_draft": "a 132k-parameter draft of so101_pdvla for assisted generation",
    "aloha_pdvla": "ALOHA transfer-cube, noise on the joint state in training",
}


def checkpoint_path(name: str) -> Path:
    """Folder of the shipped checkpoint ``name`` (a LeRobot ``pdvla`` checkpoint: config + safetensors)."""
    if name not in SHIPPED:
        raise ValueError(f"no shipped checkpoint {name!r}: choose from {sorted(SHIPPED)}")
    return Path(str(resources.files(__package__) / "checkpoints" / name))


def display_path(path: str | Path) -> str:
    """A path as result files record it, never an absolute path of this machine.

    Shipped checkpoints read ``checkpoints/<name>`` (in a clone or a wheel alike), paths under the
    working directory are relative to it, anything else keeps only its last two parts.
    """
    resolved = Path(path).resolve()
    shipped = Path(str(resources.files(__package__) / "checkpoints")).resolve()
    for base, prefix in ((shipped, Path("checkpoints")), (Path.cwd().resolve(), Path())):
        if resolved.is_relative_to(base):
            return str(prefix / resolved.relative_to(base))
    return str(Path("...", *resolved.parts[-2:]))


def main(argv: object = None) -> None:
    """``pdvla checkpoints``: each shipped checkpoint, its folder and what it is."""
    for name, what in SHIPPED.items():
        folder = checkpoint_path(name)
        missing = "" if (folder / "config.json").exists() else "  (MISSING: reinstall pdvla-generate)"
        print(f"{name:24s} {folder}{missing}\n{'':24s} {what}")
