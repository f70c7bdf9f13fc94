"""Action chunks as token sequences (pure numpy), as in PD-VLA.

A chunk holds ``m`` actions of ``D`` dimensions in time-major order, framed by a begin and an
end token: ``[BEGIN, a[0,0], ..., a[0,D-1], a[1,0], ..., a[m-1,D-1], END]``, ``l = m*D + 2`` tokens.
Jacobi decoding fills all ``l`` positions in parallel, so a malformed result (wrong length, no end
token, a text token where an action should be) is possible and must be reported, never decoded
into a silently wrong action.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, NamedTuple, overload

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .actions import ActionTokenizer

__all__ = [
    "IGNORE_INDEX",
    "ChunkFormat",
    "MalformedChunkError",
    "ParsedChunks",
    "check_format",
    "encode_chunk",
    "parse_chunk",
    "parse_chunks",
    "training_labels",
]

IGNORE_INDEX = -100  # label value ignored by torch / Hugging Face cross-entropy


class MalformedChunkError(ValueError):
    """A generated token sequence is not a well-formed action chunk.

    ``reason`` is one of ``"empty"``, ``"missing_end"``, ``"wrong_length"``, ``"non_action_id"``;
    ``position`` is the offending index in the sequence as given (or None).
    """

    def __init__(self, message: str, reason: str, position: int | None = None) -> None:
        super().__init__(message)
        self.reason = reason
        self.position = position


@dataclass(frozen=True)
class ChunkFormat:
    """Shape and framing tokens of one action chunk."""

    chunk_size: int
    action_dim: int
    begin_token_id: int
    end_token_id: int

    def __post_init__(self) -> None:
        for name in ("chunk_size", "action_dim", "begin_token_id", "end_token_id"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise TypeError(f"ChunkFormat.{name} must be an int, got {type(value).__name__}")
        if self.chunk_size < 1 or self.action_dim < 1:
            raise ValueError(f"chunk_size and action_dim must be >= 1, got {self.chunk_size} and {self.action_dim}")
        if self.begin_token_id < 0 or self.end_token_id < 0:
            raise ValueError("begin_token_id and end_token_id must be non-negative token ids")
        if self.begin_token_id == self.end_token_id:
            raise ValueError(f"begin and end tokens must differ, both are {self.begin_token_id}")

    @property
    def n_action_tokens(self) -> int:
        """``m * D``: the tokens between begin and end."""
        return self.chunk_size * self.action_dim

    @property
    def length(self) -> int:
        """``l = m * D + 2``: tokens in a full chunk including begin and end."""
        return self.n_action_tokens + 2

    def encode(self, actions: ArrayLike, tokenizer: ActionTokenizer) -> NDArray[np.int64]:
        """Same as ``encode_chunk(actions, tokenizer, self)``."""
        return encode_chunk(actions, tokenizer, self)

    def parse(self, ids: ArrayLike, tokenizer: ActionTokenizer, strict: bool = True) -> NDArray[np.float64]:
        """Same as ``parse_chunk(ids, tokenizer, self, strict)``."""
        return parse_chunk(ids, tokenizer, self, strict=strict)


def check_format(fmt: ChunkFormat, tokenizer: ActionTokenizer) -> None:
    """Raise ValueError if the framing tokens collide with action ids (chunks would be ambiguous)."""
    for name in ("begin_token_id", "end_token_id"):
        token = getattr(fmt, name)
        if bool(tokenizer.is_action_id(token)):
            raise ValueError(
                f"ChunkFormat.{name}={token} is an action id ({tokenizer.first_action_id}.."
                f"{tokenizer.vocab_size - 1}); use a dedicated special token outside the action bins"
            )


def encode_chunk(actions: ArrayLike, tokenizer: ActionTokenizer, fmt: ChunkFormat) -> NDArray[np.int64]:
    """Token ids ``[l]`` for actions ``[m, D]`` (or ``[B, l]`` for a batch ``[B, m, D]``)."""
    check_format(fmt, tokenizer)
    arr = np.asarray(actions, dtype=np.float64)
    expected = (fmt.chunk_size, fmt.action_dim)
    if arr.ndim not in (2, 3) or arr.shape[-2:] != expected:
        raise ValueError(f"actions must have shape {list(expected)} or [B, *{list(expected)}], got {arr.shape}")
    body = tokenizer.encode(arr).reshape(*arr.shape[:-2], fmt.n_action_tokens)  # row-major = time-major
    begin = np.full((*arr.shape[:-2], 1), fmt.begin_token_id, dtype=np.int64)
    end = np.full((*arr.shape[:-2], 1), fmt.end_token_id, dtype=np.int64)
    return np.concatenate([begin, body, end], axis=-1)


def training_labels(
    input_ids: ArrayLike,
    prompt_length: int | ArrayLike | None = None,
    *,
    attention_mask: ArrayLike | None = None,
    ignore_index: int = IGNORE_INDEX,
) -> NDArray[np.int64]:
    """Labels for ``input_ids`` ``[L]`` or ``[B, L]`` (prompt followed by a chunk).

    The first ``prompt_length`` positions (an int, or one per row) and padding positions
    (``attention_mask == 0``) become ``ignore_index`` so the loss is on the chunk tokens only.
    Count the begin token in ``prompt_length`` if it is fed as part of the prompt.
    """
    ids = np.asarray(input_ids)
    if ids.dtype.kind not in "iu" or ids.ndim not in (1, 2):
        raise ValueError(f"input_ids must be integer ids of shape [L] or [B, L], got {ids.dtype} {ids.shape}")
    labels = ids.astype(np.int64, copy=True)
    seq_len = ids.shape[-1]
    if prompt_length is not None:
        plen = np.asarray(prompt_length, dtype=np.int64)
        if plen.ndim > 1 or (plen.ndim == 1 and (ids.ndim != 2 or plen.shape[0] != ids.shape[0])):
            raise ValueError(f"prompt_length must be an int or one int per row, got shape {plen.shape}")
        if (plen < 0).any() or (plen > seq_len).any():
            raise ValueError(f"prompt_length must be within [0, {seq_len}], got {plen.tolist()}")
        limit = plen[:, None] if plen.ndim == 1 else plen
        labels[np.broadcast_to(np.arange(seq_len) < limit, ids.shape)] = ignore_index
    if attention_mask is not None:
        att = np.asarray(attention_mask)
        if att.shape != ids.shape:
            raise ValueError(f"attention_mask shape {att.shape} differs from input_ids shape {ids.shape}")
        labels[att == 0] = ignore_index
    return labels


def _find_structure(ids: NDArray[np.int64], fmt: ChunkFormat) -> tuple[int, str | None, str, int | None]:
    """Offset of the first action token, plus an error (message, reason, position) if the frame is wrong."""
    if ids.size == 0:
        return 0, f"empty sequence; expected {fmt.length} tokens (begin optional)", "empty", None
    start = 1 if ids[0] == fmt.begin_token_id else 0
    expected_end = start + fmt.n_action_tokens
    ends = np.flatnonzero(ids[start:] == fmt.end_token_id)
    if ends.size == 0:
        after = "the begin token and " if start else ""
        msg = (
            f"missing end token {fmt.end_token_id}: not among the {ids.size} tokens (expected at position "
            f"{expected_end}, after {after}{fmt.n_action_tokens} action tokens); generation may have stopped "
            f"early, allow >= {fmt.length} new tokens"
        )
        return start, msg, "missing_end", None
    end_pos = start + int(ends[0])
    if end_pos != expected_end:
        msg = (
            f"wrong length: end token {fmt.end_token_id} at position {end_pos} but expected at "
            f"{expected_end} ({end_pos - start} action tokens, expected "
            f"{fmt.chunk_size}x{fmt.action_dim}={fmt.n_action_tokens})"
        )
        return start, msg, "wrong_length", end_pos
    if ids.size != end_pos + 1:
        msg = (
            f"wrong length: {ids.size - end_pos - 1} unexpected token(s) after the end token at position "
            f"{end_pos} (first: id {int(ids[end_pos + 1])} at position {end_pos + 1}); expected "
            f"{end_pos + 1} tokens in total"
        )
        return start, msg, "wrong_length", end_pos + 1
    return start, None, "", None


def _parse_one(
    ids: ArrayLike, tokenizer: ActionTokenizer, fmt: ChunkFormat
) -> tuple[NDArray[np.float64], MalformedChunkError | None]:
    """Decoded actions (NaN where untrustworthy) and the first problem found, if any."""
    arr = np.asarray(ids)
    if arr.ndim != 1 or (arr.size and arr.dtype.kind not in "iu"):
        raise TypeError(f"a chunk must be a 1-D sequence of integer ids, got {arr.dtype} {arr.shape}")
    arr = arr.astype(np.int64, copy=False)
    shape = (fmt.chunk_size, fmt.action_dim)
    start, msg, reason, position = _find_structure(arr, fmt)
    if msg is not None:
        return np.full(shape, np.nan), MalformedChunkError(msg, reason, position)
    body = arr[start : start + fmt.n_action_tokens]
    actions = tokenizer.decode(body, strict=False).reshape(shape)
    bad = np.flatnonzero(~tokenizer.is_action_id(body))
    if bad.size:
        p = start + int(bad[0])
        t, d = divmod(int(bad[0]), fmt.action_dim)
        more = f" ({bad.size - 1} more non-action id(s) after it)" if bad.size > 1 else ""
        msg = (
            f"non-action id {int(arr[p])} at position {p} (action {t}, dim {d}); action ids are "
            f"{tokenizer.first_action_id}..{tokenizer.vocab_size - 1}{more}"
        )
        return actions, MalformedChunkError(msg, "non_action_id", p)
    return actions, None


def parse_chunk(
    ids: ArrayLike, tokenizer: ActionTokenizer, fmt: ChunkFormat, strict: bool = True
) -> NDArray[np.float64]:
    """Actions ``[m, D]`` from one generated chunk ``[l]`` (or ``[l - 1]`` without the begin token).

    ``strict=True`` raises ``MalformedChunkError`` on any defect. ``strict=False`` returns NaN
    instead: at non-action positions, or everywhere if the framing (length, end token) is wrong.
    """
    check_format(fmt, tokenizer)
    actions, error = _parse_one(ids, tokenizer, fmt)
    if error is not None and strict:
        raise error
    return actions


class ParsedChunks(NamedTuple):
    """Result of ``parse_chunks(strict=False)``: actions ``[B, m, D]``, ``valid[B]`` and reasons."""

    actions: NDArray[np.float64]
    valid: NDArray[np.bool_]
    errors: list[str | None]


def _strip_padding(row: NDArray[np.int64], pad_token_id: int | None) -> NDArray[np.int64]:
    if pad_token_id is None or row.size == 0:
        return row
    keep = np.flatnonzero(row != pad_token_id)
    return row[: keep[-1] + 1] if keep.size else row[:0]


@overload
def parse_chunks(
    ids: ArrayLike | Sequence[ArrayLike],
    tokenizer: ActionTokenizer,
    fmt: ChunkFormat,
    strict: Literal[True] = ...,
    pad_token_id: int | None = ...,
) -> NDArray[np.float64]: ...


@overload
def parse_chunks(
    ids: ArrayLike | Sequence[ArrayLike],
    tokenizer: ActionTokenizer,
    fmt: ChunkFormat,
    strict: Literal[False],
    pad_token_id: int | None = ...,
) -> ParsedChunks: ...


def parse_chunks(
    ids: ArrayLike | Sequence[ArrayLike],
    tokenizer: ActionTokenizer,
    fmt: ChunkFormat,
    strict: bool = True,
    pad_token_id: int | None = None,
) -> NDArray[np.float64] | ParsedChunks:
    """Parse a batch of chunks: a ``[B, L]`` array or a list of (possibly ragged) id sequences.

    Trailing ``pad_token_id`` tokens are removed from each row first. ``strict=True`` returns
    actions ``[B, m, D]`` or raises ``MalformedChunkError`` naming the first bad row;
    ``strict=False`` returns ``ParsedChunks(actions, valid, errors)`` with NaN in invalid rows
    as described in ``parse_chunk``.
    """
    check_format(fmt, tokenizer)
    if pad_token_id is not None and (
        pad_token_id in (fmt.begin_token_id, fmt.end_token_id) or bool(tokenizer.is_action_id(pad_token_id))
    ):
        raise ValueError(f"pad_token_id={pad_token_id} must differ from the begin, end and action ids")
    if isinstance(ids, np.ndarray) and ids.ndim != 2:
        raise ValueError(f"a batch of chunks must be 2-D [B, L], got shape {ids.shape}")
    rows = list(ids)
    results = [_parse_one(_strip_padding(np.asarray(r), pad_token_id), tokenizer, fmt) for r in rows]
    shape = (len(results), fmt.chunk_size, fmt.action_dim)
    actions = np.stack([a for a, _ in results]) if results else np.empty(shape)
    if strict:
        for i, (_, error) in enumerate(results):
            if error is not None:
                raise MalformedChunkError(f"row {i}: {error}", error.reason, error.position)
        return actions
    valid = np.array([e is None for _, e in results], dtype=bool)
    return ParsedChunks(actions, valid, [None if e is None else str(e) for _, e in results])
