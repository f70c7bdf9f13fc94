"""Counting the host reads a decoding loop makes: on a GPU each one waits for the device (a stall).

A Python loop around a model reads device values whenever it branches on them: ``int(t)``, ``bool(t)``,
``t.item()``, ``t.tolist()``, ``t.nonzero()`` or indexing with a boolean mask (whose result size depends on the
data). On a CPU these cost nothing, so a CPU timing cannot show them; :class:`HostReads` counts them instead,
by name, through a ``TorchFunctionMode`` (it sees every tensor call made while it is active, the model's own
included), so the count is the same on any device. ``tests/test_syncs.py`` holds each decoding path to its count.
"""

from __future__ import annotations

from collections import Counter
from typing import Any

import torch
from torch.overrides import TorchFunctionMode

__all__ = ["HOST_READS", "HostReads"]

HOST_READS = frozenset({"item", "tolist", "__bool__", "__int__", "__float__", "__index__", "nonzero", "numpy"})


def _bool_mask(index: Any) -> bool:
    items = index if isinstance(index, tuple) else (index,)
    return any(isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in items)


class HostReads(TorchFunctionMode):
    """``with HostReads() as reads: ...``; then ``reads.count`` (by operation) and ``reads.total``.

    ``outside``: a module whose own forward is not counted (the model's reads belong to its release, e.g.
    transformers 4.57's mask code reads one per call), so that the count is the decoding loop's alone.
    """

    def __init__(self, outside: torch.nn.Module | None = None) -> None:
        super().__init__()
        self.count: Counter[str] = Counter()
        self._inside = 0
        self._outside = outside
        self._hooks: list[Any] = []

    def __enter__(self) -> HostReads:
        if self._outside is not None:
            self._hooks = [
                self._outside.register_forward_pre_hook(lambda *_: self._step(1)),
                self._outside.register_forward_hook(lambda *_: self._step(-1)),
            ]
        return super().__enter__()

    def __exit__(self, *exc: Any) -> None:
        for hook in self._hooks:
            hook.remove()
        super().__exit__(*exc)

    def _step(self, by: int) -> None:
        self._inside += by

    def __torch_function__(self, func: Any, types: Any, args: tuple = (), kwargs: dict | None = None) -> Any:
        name = getattr(func, "__name__", "")
        if self._inside:
            pass
        elif name in HOST_READS:
            self.count[name] += 1
        elif name in ("__getitem__", "__setitem__") and len(args) > 1 and _bool_mask(args[1]):
            self.count[f"{name} with a boolean mask"] += 1
        return func(*args, **(kwargs or {}))

    @property
    def total(self) -> int:
        return sum(self.count.values())
