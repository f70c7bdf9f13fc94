"""Where the trained policies are and how to load one: the one place sim, bench and deploy ask.

The checkpoints shipped inside the package (package data) are found the same way from a clone or a wheel.
In a clone they live in ``src/pdvla_generate/checkpoints`` (``checkpoints/`` at the repository root is
a link to it); a ``pip install`` puts them next to the code, so ``pdvla sim demo`` and ``pdvla bench``
run without the repository. ``pdvla checkpoints`` prints where they are.

A policy folder loads two ways: :func:`load_vla` gives the ``VLAPolicy`` inside either folder kind (its own
``vla_config.json`` folder, or a LeRobot ``pdvla`` checkpoint) for decoding-level work, and
:func:`load_lerobot_policy` gives LeRobot's ``PDVLAPolicy`` for the closed loop. Both import the model
code only when called, so ``pdvla checkpoints`` stays light.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .vla.modeling_vla import VLAPolicy

__all__ = ["SHIPPED", "checkpoint_path", "display_path", "load_lerobot_policy", "load_vla", "main"]

SHIPPED = {
    "so101_pdvla_dagger": "SO-101 pick-and-place, DAgger on the stateless labeller: the demo's policy (+ guess head)",
    "so101_pdvla": "SO-101 pick-and-place, behaviour cloning: the replay benchmark's policy",
    "so101_pdvla_distilled": "so101_pdvla after consistency distillation on its own Jacobi trajectories",
    "so101_pdvla_draft": "a 132k-parameter draft of so101_pdvla for assisted generation",
    "aloha_pdvla": "ALOHA transfer-cube, noise on the joint state in training",
    "metaworld_mt10_pdvla": "Meta-World MT10, one policy for ten tasks, the task description in the prompt",
    "libero_object_pdvla": "LIBERO-Object, one policy for ten tasks, 7-DoF actions in 37-token chunks (the paper's l)",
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


def load_vla(path: str | Path) -> tuple[VLAPolicy, list[str], list[str]]:
    """A ``VLAPolicy`` with the dataset keys it reads: from its own folder or from a LeRobot checkpoint."""
    from .vla.modeling_vla import VLAPolicy

    path = Path(path)
    if (path / "vla_config.json").exists():
        from .sim.episodes import ENV_STATE, IMAGE_PREFIX, STATE

        policy = VLAPolicy.from_pretrained(path)
        cameras = [IMAGE_PREFIX + name for name in policy.config.camera_names]
        return policy, [STATE, ENV_STATE] if policy.config.state_dim else [], cameras
    if (path / "config.json").exists():
        try:
            from .lerobot.modeling_pdvla import PDVLAPolicy
        except ImportError as err:
            raise SystemExit(
                f"{path} is a LeRobot checkpoint, which needs lerobot to load ({err}); "
                "run `bash scripts/sim_venv.sh` and use .venv-sim/bin/pdvla, or pass a VLAPolicy folder"
            ) from err
        wrapped = PDVLAPolicy.from_pretrained(str(path))
        return wrapped.vla, list(wrapped.config.state_keys), list(wrapped.config.camera_keys)
    raise SystemExit(f"{path}: no vla_config.json (VLAPolicy folder) or config.json (LeRobot checkpoint) in it")


def load_lerobot_policy(path: str | Path) -> Any:
    """LeRobot's ``PDVLAPolicy`` from a ``pdvla`` checkpoint folder (needs lerobot)."""
    from .lerobot.modeling_pdvla import PDVLAPolicy

    if not (Path(path) / "config.json").exists():
        raise SystemExit(f"{path} is not a pdvla LeRobot checkpoint (no config.json); run `pdvla sim train` first")
    return PDVLAPolicy.from_pretrained(str(path))


def main(argv: object = None) -> None:
    """``pdvla checkpoints``: each shipped checkpoint, its folder and what it is."""
    for name, what in SHIPPED.items():
        folder = checkpoint_path(name)
        missing = "" if (folder / "config.json").exists() else "  (MISSING: reinstall pdvla-generate)"
        print(f"{name:24s} {folder}{missing}\n{'':24s} {what}")
