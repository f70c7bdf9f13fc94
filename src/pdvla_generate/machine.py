"""Which machine a number comes from, and a clock that waits for the accelerator."""

from __future__ import annotations

import os
import platform
import time
from typing import Any

import torch

__all__ = ["THREADS_VARIABLE", "machine_info", "pin_threads", "timed"]

THREADS_VARIABLE = "PDVLA_TORCH_THREADS"


def pin_threads(default: int = 1) -> int:
    """Fix torch's intra-op threads before anything is timed, and say so; returns the count.

    With torch's default (one thread per core) on a loaded 2-core machine the threads fight the
    other load and every figure collapses 25-50x, Jacobi's windows more than AR's single tokens.
    One thread is the default for the small models here; ``PDVLA_TORCH_THREADS=N`` overrides it.
    """
    text = os.environ.get(THREADS_VARIABLE, str(default))
    if not text.isdigit() or int(text) < 1:
        raise SystemExit(f"{THREADS_VARIABLE} must be a positive integer, got {text!r}")
    torch.set_num_threads(int(text))
    print(f"torch threads: {torch.get_num_threads()} (pinned; set {THREADS_VARIABLE}=N to change)", flush=True)
    return torch.get_num_threads()


def machine_info() -> dict[str, Any]:
    info = {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "device": "cpu",
    }
    try:
        import transformers

        info["transformers"] = transformers.__version__
    except ImportError:  # pragma: no cover - transformers is a core dependency
        pass
    if torch.cuda.is_available():
        info["device"] = torch.cuda.get_device_name(0)
    return info


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn: Any, device: torch.device) -> tuple[Any, float]:
    """``fn()`` and its wall time in seconds, synchronising a GPU before and after."""
    _sync(device)
    start = time.perf_counter()
    out = fn()
    _sync(device)
    return out, time.perf_counter() - start
