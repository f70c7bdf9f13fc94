"""Action discretisation and normalisation for tokenized robot actions (pure numpy).

PD-VLA decodes OpenVLA-style action tokens, so the numerics here must match OpenVLA exactly:
continuous actions in ``[low, high]`` are cut into ``n_bins`` uniform bins and each bin is
mapped onto one of the ``n_bins`` *least-used* ids at the top of the language-model vocabulary.
An id produced by the model that is not one of those is never silently turned into an action.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .io import atomic_write_text

__all__ = ["ActionNormalizer", "ActionTokenizer"]

_MAX_REPORTED = 8  # how many offending ids an error message lists before summarising


def _as_int_ids(ids: ArrayLike, what: str = "ids") -> NDArray[np.int64]:
    """Token ids as an int64 array; floats are rejected because a float id is always a caller bug."""
    arr = np.asarray(ids)
    if arr.size == 0:
        return arr.astype(np.int64).reshape(arr.shape)
    if arr.dtype.kind not in "iu":
        raise TypeError(f"{what} must be integer token ids, got an array of dtype {arr.dtype}")
    return arr.astype(np.int64, copy=False)


def _format_positions(mask: NDArray[np.bool_], ids: NDArray[np.int64]) -> str:
    """List the first few (position, id) pairs where ``mask`` is True, for error messages."""
    positions = np.argwhere(mask)
    shown = []
    for pos in positions[:_MAX_REPORTED]:
        index = tuple(int(p) for p in pos)
        key: Any = index[0] if len(index) == 1 else index
        shown.append(f"position {key}: id {int(ids[index])}")
    more = len(positions) - len(shown)
    suffix = f" (and {more} more)" if more > 0 else ""
    return "; ".join(shown) + suffix


class ActionTokenizer:
    """Map continuous actions to OpenVLA action-token ids and back.

    Numerics (identical to OpenVLA): ``bins = linspace(low, high, n_bins)``,
    ``encode(a) = vocab_size - digitize(clip(a, low, high), bins)`` and
    ``decode(ids) = bin_centers[clip(vocab_size - ids - 1, 0, n_bins - 2)]``.
    Encoded ids therefore lie in ``[vocab_size - n_bins, vocab_size - 1]``.

    With ``zero_bin=True`` the decoded value of the bin that contains 0 is snapped to exactly 0.0:
    OpenVLA bin centres are never exactly zero, but some environments (e.g. SO-101) only hold
    position for an exact zero action.
    """

    def __init__(
        self,
        vocab_size: int,
        n_bins: int = 256,
        low: float = -1.0,
        high: float = 1.0,
        zero_bin: bool = False,
    ) -> None:
        _check_int("vocab_size", vocab_size)
        _check_int("n_bins", n_bins)
        if n_bins < 2:
            raise ValueError(f"n_bins must be >= 2 (one bin needs two edges), got {n_bins}")
        if n_bins >= vocab_size:
            raise ValueError(
                f"n_bins ({n_bins}) must be smaller than vocab_size ({vocab_size}): action bins reuse the "
                "least-used ids at the top of the vocabulary and must leave ordinary tokens free"
            )
        low, high = float(low), float(high)
        if not (math.isfinite(low) and math.isfinite(high)):
            raise ValueError(f"low and high must be finite, got low={low}, high={high}")
        if not low < high:
            raise ValueError(f"low must be < high, got low={low}, high={high}")
        self.vocab_size = int(vocab_size)
        self.n_bins = int(n_bins)
        self.low = low
        self.high = high
        self.zero_bin = bool(zero_bin)
        self.bins: NDArray[np.float64] = np.linspace(low, high, self.n_bins)
        centers = (self.bins[:-1] + self.bins[1:]) / 2.0
        if self.zero_bin:
            if not low <= 0.0 <= high:
                raise ValueError(f"zero_bin=True needs 0 inside [low, high], got [{low}, {high}]")
            centers[self._center_index(self.encode(0.0))] = 0.0
        centers.setflags(write=False)
        self.bins.setflags(write=False)
        self._centers = centers

    def __repr__(self) -> str:
        return (
            f"ActionTokenizer(vocab_size={self.vocab_size}, n_bins={self.n_bins}, low={self.low}, "
            f"high={self.high}, zero_bin={self.zero_bin})"
        )

    @property
    def bin_centers(self) -> NDArray[np.float64]:
        """The ``n_bins - 1`` values ``decode`` can return (with the zero bin snapped if enabled)."""
        return self._centers

    @property
    def bin_width(self) -> float:
        """Distance between bin edges; a round trip is accurate to half of this."""
        return (self.high - self.low) / (self.n_bins - 1)

    @property
    def first_action_id(self) -> int:
        """Smallest action id (``vocab_size - n_bins``)."""
        return self.vocab_size - self.n_bins

    @property
    def action_token_ids(self) -> NDArray[np.int64]:
        """Sorted ids ``encode`` can produce: ``vocab_size - n_bins .. vocab_size - 1``."""
        return np.arange(self.first_action_id, self.vocab_size, dtype=np.int64)

    def is_action_id(self, ids: ArrayLike) -> NDArray[np.bool_]:
        """Boolean mask (same shape as ``ids``) of the ids that decode to an action value."""
        arr = _as_int_ids(ids)
        return (arr >= self.first_action_id) & (arr < self.vocab_size)

    def encode(self, actions: ArrayLike) -> NDArray[np.int64]:
        """Token ids (int64, same shape) for actions of any shape ``[..., D]``.

        Values outside ``[low, high]`` (including +-inf) are clipped like in OpenVLA. NaN is rejected:
        ``digitize`` would silently put it in the top bin, i.e. emit a maximal action.
        """
        arr = np.asarray(actions, dtype=np.float64)
        if np.isnan(arr).any():
            where = np.argwhere(np.isnan(arr))[:_MAX_REPORTED].tolist()
            raise ValueError(f"cannot tokenize NaN actions (NaN at index {where}); clean or mask them first")
        ids = self.vocab_size - np.digitize(np.clip(arr, self.low, self.high), self.bins)
        return np.asarray(ids, dtype=np.int64)

    def _center_index(self, ids: ArrayLike) -> NDArray[np.int64]:
        return np.clip(self.vocab_size - np.asarray(ids, dtype=np.int64) - 1, 0, self.n_bins - 2)

    def decode(self, ids: ArrayLike, strict: bool = True) -> NDArray[np.float64]:
        """Continuous actions (float64, same shape) for action-token ids.

        ``strict=True`` raises ``ValueError`` listing the positions of ids that are not action ids
        (OpenVLA would clip them onto an edge bin, i.e. emit a wrong action). ``strict=False``
        returns NaN at those positions instead, so callers can detect and handle them.
        """
        arr = _as_int_ids(ids)
        valid = self.is_action_id(arr)
        if strict and not valid.all():
            raise ValueError(
                f"{int((~valid).sum())} id(s) are not action tokens ({_format_positions(~valid, arr)}); "
                f"action ids are {self.first_action_id}..{self.vocab_size - 1}. Strip prompt and special "
                "tokens (e.g. chunk begin/end) before decoding, or pass strict=False to get NaN there."
            )
        values = self._centers[self._center_index(arr)]
        return np.where(valid, values, np.nan)


def _check_int(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")


_MODES = ("q99", "mean_std")
_STAT_KEYS = ("q01", "q99", "mean", "std", "min", "max")
_REQUIRED = {"q99": ("q01", "q99"), "mean_std": ("mean", "std")}
_FORMAT = "pdvla_generate.ActionNormalizer"
_VERSION = 1


def _as_vector(name: str, value: ArrayLike) -> NDArray[np.float64]:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"statistic {name!r} must be a non-empty 1-D vector, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"statistic {name!r} must be finite, got {arr.tolist()}")
    return arr


class ActionNormalizer:
    """Per-dimension action (un)normalisation from dataset statistics.

    ``mode="q99"`` (OpenVLA's default) maps ``[q01, q99]`` linearly to ``[-1, 1]`` and clips;
    ``mode="mean_std"`` standardises as ``(a - mean) / std`` without clipping. Dimensions where
    ``mask`` is False (e.g. an already-binary gripper) pass through unchanged. Degenerate dimensions
    (``q99 == q01`` or ``std == 0``) normalise to 0 and unnormalise to ``q01`` / ``mean``, so no
    division by zero ever happens.
    """

    def __init__(
        self,
        stats: Mapping[str, ArrayLike],
        mode: str = "q99",
        mask: ArrayLike | None = None,
    ) -> None:
        if mode not in _MODES:
            raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")
        missing = [k for k in _REQUIRED[mode] if k not in stats]
        if missing:
            raise ValueError(f"mode {mode!r} needs statistics {list(_REQUIRED[mode])}; missing {missing}")
        self.mode = mode
        self.stats: dict[str, NDArray[np.float64]] = {k: _as_vector(k, stats[k]) for k in _STAT_KEYS if k in stats}
        dims = {k: v.shape[0] for k, v in self.stats.items()}
        if len(set(dims.values())) != 1:
            raise ValueError(f"all statistics must have the same length, got {dims}")
        self.action_dim = next(iter(dims.values()))
        self.mask = self._check_mask(mask)
        if "q01" in self.stats and "q99" in self.stats and (self.stats["q01"] > self.stats["q99"]).any():
            raise ValueError("statistics must satisfy q01 <= q99 in every dimension")
        if "std" in self.stats and (self.stats["std"] < 0).any():
            raise ValueError("statistic 'std' must be >= 0")
        for arr in self.stats.values():
            arr.setflags(write=False)

    def _check_mask(self, mask: ArrayLike | None) -> NDArray[np.bool_]:
        if mask is None:
            return np.ones(self.action_dim, dtype=bool)
        arr = np.asarray(mask)
        if arr.dtype != np.bool_:
            raise TypeError(f"mask must be booleans (True = normalise that dimension), got dtype {arr.dtype}")
        if arr.shape != (self.action_dim,):
            raise ValueError(f"mask must have shape ({self.action_dim},), got {arr.shape}")
        return arr.copy()

    def __repr__(self) -> str:
        mask = self.mask.tolist()
        return f"ActionNormalizer(mode={self.mode!r}, action_dim={self.action_dim}, mask={mask})"

    @classmethod
    def from_stats(cls, stats: Mapping[str, Any], mode: str = "q99", mask: ArrayLike | None = None) -> ActionNormalizer:
        """Build from a statistics dict (keys among q01, q99, mean, std, min, max, optional mask).

        OpenVLA's nested ``{"action": {...}}`` layout is accepted too. An explicit ``mask``
        argument overrides the dict's mask.
        """
        if "action" in stats and isinstance(stats["action"], Mapping):
            stats = stats["action"]
        if mask is None and stats.get("mask") is not None:
            mask = np.asarray(stats["mask"], dtype=bool)
        return cls({k: stats[k] for k in _STAT_KEYS if k in stats}, mode=mode, mask=mask)

    @classmethod
    def from_data(cls, data: ArrayLike, mode: str = "q99", mask: ArrayLike | None = None) -> ActionNormalizer:
        """Compute q01, q99, mean, std, min and max per dimension from actions of shape ``[N, D]``."""
        arr = np.asarray(data, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] == 0:
            raise ValueError(f"data must have shape [N, D] with N, D >= 1, got {arr.shape}")
        if not np.isfinite(arr).all():
            raise ValueError("data contains NaN or inf; clean it before computing statistics")
        stats = {
            "q01": np.quantile(arr, 0.01, axis=0),
            "q99": np.quantile(arr, 0.99, axis=0),
            "mean": arr.mean(axis=0),
            "std": arr.std(axis=0),
            "min": arr.min(axis=0),
            "max": arr.max(axis=0),
        }
        return cls(stats, mode=mode, mask=mask)

    def _check_last_dim(self, arr: NDArray[np.float64], name: str) -> None:
        if arr.ndim == 0 or arr.shape[-1] != self.action_dim:
            raise ValueError(f"{name} must have shape [..., {self.action_dim}], got {arr.shape}")

    def normalize(self, actions: ArrayLike) -> NDArray[np.float64]:
        """Normalised actions (float64, same shape ``[..., D]``); q99 mode clips to ``[-1, 1]``."""
        arr = np.asarray(actions, dtype=np.float64)
        self._check_last_dim(arr, "actions")
        if self.mode == "q99":
            q01, q99 = self.stats["q01"], self.stats["q99"]
            span = q99 - q01
            safe = np.where(span > 0, span, 1.0)
            x = np.clip(2.0 * (arr - q01) / safe - 1.0, -1.0, 1.0)
        else:
            mean, std = self.stats["mean"], self.stats["std"]
            span = std
            x = (arr - mean) / np.where(std > 0, std, 1.0)
        x = np.where(span > 0, x, 0.0)
        return np.where(self.mask, x, arr)

    def unnormalize(self, normalized: ArrayLike) -> NDArray[np.float64]:
        """Inverse of ``normalize`` (exact up to float rounding for actions inside the range)."""
        arr = np.asarray(normalized, dtype=np.float64)
        self._check_last_dim(arr, "normalized actions")
        if self.mode == "q99":
            q01, q99 = self.stats["q01"], self.stats["q99"]
            a = 0.5 * (arr + 1.0) * (q99 - q01) + q01
        else:
            a = arr * self.stats["std"] + self.stats["mean"]
        return np.where(self.mask, a, arr)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable description (plain lists and floats) that ``from_dict`` restores exactly."""
        return {
            "format": _FORMAT,
            "version": _VERSION,
            "mode": self.mode,
            "mask": [bool(m) for m in self.mask],
            "stats": {k: [float(x) for x in v] for k, v in self.stats.items()},
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ActionNormalizer:
        """Restore a normaliser written by ``to_dict``."""
        fmt, version = data.get("format"), data.get("version")
        if fmt != _FORMAT:
            raise ValueError(f"not an ActionNormalizer dict (format={fmt!r}, expected {_FORMAT!r})")
        if version != _VERSION:
            raise ValueError(f"unsupported ActionNormalizer version {version!r} (expected {_VERSION})")
        mask = data.get("mask")
        mask_arr = None if mask is None else np.asarray(mask, dtype=bool)
        return cls(data["stats"], mode=data["mode"], mask=mask_arr)

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write as JSON atomically: a temp file in the same folder is ``os.replace``d over ``path``.

        A crash or a serialisation error therefore never leaves a truncated file behind, and an
        existing file at ``path`` stays intact until the new one is complete.
        """
        target = Path(path)
        text = json.dumps(self.to_dict(), indent=2, allow_nan=False) + "\n"
        atomic_write_text(target, text)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> ActionNormalizer:
        """Read a normaliser written by ``save``."""
        with open(path, encoding="utf-8") as f:
            return cls.from_dict(json.load(f))
