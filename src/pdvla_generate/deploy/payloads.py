"""What the policy server and the robot client accept off the wire.

LeRobot's async pair sends pickles both ways (the policy spec and each observation to the server, each action
chunk back), and unpickling a stranger's bytes runs whatever callable they name. Here every payload goes
through :func:`safe_loads`, an unpickler that resolves only the globals an observation, a policy spec and an
action chunk are made of: LeRobot's own dataclasses, numpy arrays and scalars, torch tensors and plain
containers. Anything else (``os.system``, ``builtins.eval``, ``subprocess.Popen``, ...) is refused before it
is called. A torch tensor's storage arrives as ``torch.save`` bytes that torch's own loader would read with
``weights_only=False``, a second full unpickler; here those bytes go to torch's restricted
``weights_only=True`` loader instead.

The policy spec also names the checkpoint folder the server loads: :func:`checkpoint_problem` accepts it only
inside the directories the server was started with (``--checkpoint_dir``), after resolving links and ``..``.
"""

from __future__ import annotations

import io
import pickle  # nosec: only through the allow-list unpickler below
from collections.abc import Iterable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

__all__ = ["ALLOWED_GLOBALS", "RefusedPayload", "checkpoint_problem", "safe_loads", "safe_pickle_module"]

_NUMPY = ("numpy._core.multiarray", "numpy.core.multiarray")
_NUMERIC = ("numpy._core.numeric", "numpy.core.numeric")
_TORCH_DTYPES = ("float16", "bfloat16", "float32", "float64", "uint8", "int8", "int16", "int32", "int64", "bool")
ALLOWED_GLOBALS: frozenset[tuple[str, str]] = frozenset(
    {("lerobot.async_inference.helpers", name) for name in ("TimedObservation", "TimedAction", "RemotePolicyConfig")}
    | {("lerobot.configs.types", name) for name in ("PolicyFeature", "FeatureType", "NormalizationMode")}
    | {(module, name) for module in _NUMPY for name in ("_reconstruct", "scalar")}
    | {(module, "_frombuffer") for module in _NUMERIC}
    | {("numpy", "ndarray"), ("numpy", "dtype"), ("collections", "OrderedDict"), ("torch._utils", "_rebuild_tensor_v2")}
    | {("torch", name) for name in _TORCH_DTYPES}
    | {("builtins", name) for name in ("set", "frozenset", "complex", "bytearray", "slice")}
)


class RefusedPayload(pickle.UnpicklingError):
    """A payload that names a global outside :data:`ALLOWED_GLOBALS`; nothing it names was called."""


def _storage_from_bytes(data: bytes) -> Any:
    """A tensor's storage, read by torch's restricted loader (never the full unpickler torch itself uses here)."""
    import torch

    return torch.load(io.BytesIO(data), weights_only=True)


class _AllowListUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) == ("torch.storage", "_load_from_bytes"):
            return _storage_from_bytes
        if (module, name) not in ALLOWED_GLOBALS:
            raise RefusedPayload(
                f"refused a payload naming {module}.{name}: an observation, a policy spec or an action chunk holds "
                "only LeRobot's dataclasses, numpy arrays, torch tensors and plain values, so nothing was run"
            )
        return super().find_class(module, name)


def safe_loads(data: bytes) -> Any:
    """``pickle.loads`` that resolves only :data:`ALLOWED_GLOBALS` (raises :class:`RefusedPayload` otherwise)."""
    return _AllowListUnpickler(io.BytesIO(data)).load()


def safe_pickle_module() -> SimpleNamespace:
    """A stand-in for the ``pickle`` module inside LeRobot's server and client: safe ``loads``, plain ``dumps``."""
    return SimpleNamespace(loads=safe_loads, dumps=pickle.dumps, UnpicklingError=pickle.UnpicklingError)


def checkpoint_problem(path: str, allowed: Iterable[str | Path]) -> str | None:
    """Why the server must not load ``path`` (None: it is an existing folder inside one of ``allowed``)."""
    roots = [Path(a).expanduser().resolve() for a in allowed]
    listed = ", ".join(str(r) for r in roots) or "none"
    target = Path(str(path)).expanduser()
    resolved = target.resolve()
    if not any(resolved == root or resolved.is_relative_to(root) for root in roots):
        return (
            f"refused the checkpoint {str(path)!r}: it is outside the directories this server loads policies from "
            f"({listed}); start the server with --checkpoint_dir=<a folder holding it> to serve it"
        )
    if not resolved.is_dir():
        return f"refused the checkpoint {str(path)!r}: no such folder on the server"
    return None
