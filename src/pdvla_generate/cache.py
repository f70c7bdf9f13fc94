"""KV-cache roll-back across transformers releases and cache types.

A Jacobi pass writes the whole window into the cache; only the converged prefix may stay. Every
cache type forgets the rest differently, and transformers changed the ``crop`` signature
(4.x: a length or a negative count; 5.27: only a negative count). 4.40 models hand back the
legacy format, a tuple of per-layer (key, value) tuples, which is rolled back by slicing.
Everything that touches a cache's length lives here, so the decoding loop only says "keep ``n``
positions".
"""

from __future__ import annotations

from typing import Any

import torch

__all__ = [
    "CacheRollbackError",
    "cache_length",
    "holds_recurrent_state",
    "is_cross_attention",
    "is_legacy",
    "is_sliding",
    "mark_cross_attention",
    "prepare_for_rollback",
    "rollback",
]


class CacheRollbackError(ValueError):
    """The cache cannot forget the unconverged part of a Jacobi window."""


def is_legacy(cache: Any) -> bool:
    """A 4.x legacy cache: a tuple of per-layer ``(key, value)`` tensors ``[batch, heads, length, dim]``."""
    return isinstance(cache, tuple) and len(cache) > 0 and isinstance(cache[0], tuple)


def _layers(cache: Any) -> list[Any]:
    return list(getattr(cache, "layers", []) or [])


def _is_recurrent(layer: Any) -> bool:
    """A linear-attention / state-space layer recording its past (transformers >= 5.27)."""
    return getattr(layer, "record_past", False) and hasattr(layer, "recurrent_states_history")


def holds_recurrent_state(layer: Any) -> bool:
    """A linear-attention / state-space layer (its conv and recurrent state summarise every past token)."""
    return hasattr(layer, "conv_states") or hasattr(layer, "recurrent_states")


def is_sliding(layer: Any) -> bool:
    """A sliding-window attention layer."""
    return getattr(layer, "sliding_window", None) is not None or "Sliding" in type(layer).__name__


def prepare_for_rollback(cache: Any, max_length: int, window: int = 1) -> bool:
    """Make ``cache`` croppable if the release allows it and say whether roll-back will work.

    ``max_length`` is the longest the cache will get (prompt plus every generated token plus a
    full window). Sliding-window layers that cannot record the past lose states they would need
    once they are full, so they only roll back while ``max_length`` stays below the window.
    ``window`` is the most tokens one pass feeds: recurrent (linear-attention, state-space) layers
    then keep the state after each of them, so a crop restores the state after the last kept token.
    """
    if cache is None:
        return False
    if is_legacy(cache):
        return True
    if hasattr(cache, "activate_past_recording"):
        try:
            cache.activate_past_recording(recurrent_states_to_keep=window)
        except TypeError:  # a release whose recording takes no window keeps no per-token recurrent states
            cache.activate_past_recording()
            if any(holds_recurrent_state(layer) for layer in _layers(cache)):
                return False
        return bool(getattr(cache, "is_croppable", True))
    if any(holds_recurrent_state(layer) for layer in _layers(cache)):
        return False  # before 5.27 a linear-attention layer's crop keeps the rejected guesses in its state
    if not hasattr(cache, "crop") and "Static" not in type(cache).__name__:
        return False
    for layer in _layers(cache):
        window = getattr(layer, "sliding_window", None)
        if is_sliding(layer) and window is not None and max_length >= int(window):
            return False
    return True


def mark_cross_attention(cache: Any, model: Any) -> None:
    """Mark the layers that hold cross-attention states (Mllama's image keys, listed in its text config's
    ``cross_attention_layers``): their length is the image's, not the sequence's, so roll-back leaves them whole."""
    config = model.config.get_text_config() if hasattr(model.config, "get_text_config") else model.config
    layers = _layers(cache)
    for index in getattr(config, "cross_attention_layers", None) or ():
        if 0 <= int(index) < len(layers):
            layers[int(index)].pdvla_cross_attention = True


def is_cross_attention(layer: Any) -> bool:
    """A layer :func:`mark_cross_attention` marked."""
    return bool(getattr(layer, "pdvla_cross_attention", False))


def cache_length(cache: Any) -> int:
    """Number of positions the cache holds."""
    if is_legacy(cache):
        return int(cache[0][0].shape[-2])
    return int(cache.get_seq_length())


def _check_history(layer: Any, drop: int) -> None:
    """A recurrent layer can go back ``drop`` tokens only if its model handed the cache a state per token."""
    initialised = getattr(layer, "is_recurrent_states_initialized", {})
    for index, history in layer.recurrent_states_history.items():
        if initialised.get(index) and len(history) < drop:
            raise CacheRollbackError(
                f"{type(layer).__name__} holds {len(history)} recorded recurrent states but must go back {drop} "
                "tokens: the model's state-space / linear-attention layers hand the cache only a window's last "
                "state, not one per token, so a rejected guess cannot be taken back. Use horizon=1 (exact, no "
                "speed-up) or decoding='autoregressive'."
            )


def rollback(cache: Any, current: int, keep: int) -> Any:
    """Forget positions ``keep .. current-1`` of ``cache`` and return the cache.

    ``current`` is the length the decoder tracks. Layers with ``crop`` crop; static layers without
    it (4.57, 5.5) get their stale slots zeroed, since they count their length as non-zero slots.
    A legacy tuple cache comes back as a new tuple of slices (callers must use the return value).
    """
    drop = current - keep
    if drop < 0:
        raise CacheRollbackError(f"cannot roll a cache of length {current} forward to {keep}")
    if drop == 0:
        for layer in _layers(cache):
            if _is_recurrent(layer):
                layer.crop(0)  # keeps every token, drops the recorded per-token states and the grown conv window
        return cache
    if is_legacy(cache):
        return tuple(tuple(t[..., :keep, :] for t in layer) for layer in cache)
    layers = _layers(cache)
    if not layers and hasattr(cache, "crop"):
        layers = [cache]
    if not layers:
        if "Static" in type(cache).__name__:
            return cache
        raise CacheRollbackError(f"{type(cache).__name__} has no way to roll back; use a DynamicCache")
    for layer in layers:
        _rollback_layer(layer, current, keep)
    return cache


def _rollback_layer(layer: Any, current: int, keep: int) -> None:
    drop = current - keep
    if hasattr(layer, "keys") and layer.keys is None:
        return  # never written: a model that keeps no cache re-reads the whole sequence (OpenAI GPT)
    if is_cross_attention(layer):
        return  # the image's keys and values: no guess was written there
    if _is_recurrent(layer) and drop:
        _check_history(layer, drop)
    if hasattr(layer, "crop"):
        try:
            layer.crop(-drop)  # 4.x: a negative length drops tokens; 5.27: only negative counts
        except ValueError as err:
            raise CacheRollbackError(
                f"{type(layer).__name__} refused to roll back {drop} positions ({err}). Use a "
                "DynamicCache, or horizon=1 (no roll-back needed), or a transformers release whose "
                "caches support activate_past_recording()."
            ) from err
        return
    keys, values = getattr(layer, "keys", None), getattr(layer, "values", None)
    if isinstance(keys, torch.Tensor) and isinstance(values, torch.Tensor):
        # static layers without crop (4.57, 5.5): clear the stale slots and move the write offset back
        keys[..., keep:current, :] = 0
        values[..., keep:current, :] = 0
        length = getattr(layer, "cumulative_length", None)  # 5.5 writes at this offset
        if isinstance(length, torch.Tensor):
            length.sub_(drop)
        elif isinstance(length, int):
            layer.cumulative_length = length - drop
        return
    raise CacheRollbackError(f"{type(layer).__name__} has no way to roll back; use a DynamicCache")
