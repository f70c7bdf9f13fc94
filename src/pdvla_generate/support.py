"""Model families whose state Jacobi decoding cannot see or take back: refused, or decoded one token per pass.

Jacobi verifies a window of guesses in one forward and then forgets the rejected part of the cache. That
is exact only when everything the model carries between steps lives in the cache it hands to generate
(attention keys and values, and on transformers >= 5.27 the recorded recurrent states of linear-attention
and state-space layers). The families below keep state elsewhere or post-process generate's output in a
way the Jacobi result does not fit; each entry says why.
"""

from __future__ import annotations

import warnings
from typing import Any

__all__ = ["FALLBACK", "REFUSED", "check_support", "supported_horizon"]

REFUSED = {
    "recurrent_gemma": (
        "keeps its recurrent and convolution state inside its modules, not in the cache, so rejected guesses "
        "would stay in that state (a multi-token window on a warm cache computes other logits)"
    ),
    "whisper": (
        "post-processes generate's output into segments and timestamps, which a Jacobi result does not carry; "
        "its long-form decoding is not greedy decoding of one block"
    ),
}

FALLBACK = {
    "idefics": (
        "its gated cross-attention to the image is not recomputed consistently for a multi-token window on a warm "
        "cache (logits drift about 2% of their scale), so only one-token passes reproduce greedy decoding"
    ),
}


def _model_type(model: Any) -> str | None:
    return getattr(getattr(model, "config", None), "model_type", None)


def check_support(model: Any) -> str | None:
    """Raise for a refused family; return why to decode one token per pass (None: full Jacobi)."""
    kind = _model_type(model)
    if kind in REFUSED:
        raise ValueError(
            f"decoding='jacobi' does not support {type(model).__name__} ({kind}): it {REFUSED[kind]}. "
            "Use decoding='autoregressive'."
        )
    return FALLBACK.get(kind)


def supported_horizon(model: Any, horizon: int, stats: Any) -> int:
    """``horizon``, or 1 with a RuntimeWarning that names the model and the reason (same output, no speed-up)."""
    reason = check_support(model)
    if reason is None or horizon == 1:
        return horizon
    warnings.warn(
        f"{type(model).__name__}: {reason}; decoding='jacobi' falls back to one token per pass (plain "
        "autoregressive steps, same output, no speed-up).",
        RuntimeWarning,
        stacklevel=3,
    )
    stats.fell_back_to_autoregressive = True
    return 1
