"""Tests for pdvla_generate.chunking: chunk layout, training labels and strict parsing."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from pdvla_generate.actions import ActionTokenizer
from pdvla_generate.chunking import (
    IGNORE_INDEX,
    ChunkFormat,
    MalformedChunkError,
    ParsedChunks,
    encode_chunk,
    parse_chunk,
    parse_chunks,
    training_labels,
)

SETTINGS = settings(max_examples=40, deadline=None)

VOCAB = 32000
BEGIN, END = 32001, 32002  # added special tokens beyond the base vocabulary
TOK = ActionTokenizer(VOCAB, 256)
FMT = ChunkFormat(chunk_size=3, action_dim=2, begin_token_id=BEGIN, end_token_id=END)
A = np.array([[-1.0, 1.0], [0.0, 0.5], [-0.25, 0.9]])


def _ids() -> np.ndarray:
    return encode_chunk(A, TOK, FMT)


def _raises(ids, reason: str, *patterns: str) -> MalformedChunkError:
    with pytest.raises(MalformedChunkError) as info:
        parse_chunk(ids, TOK, FMT)
    err = info.value
    assert isinstance(err, ValueError)
    assert err.reason == reason
    for p in patterns:
        assert p in str(err), (p, str(err))
    return err


# --- ChunkFormat -----------------------------------------------------------------------------------


def test_format_length_and_frozen() -> None:
    fmt = ChunkFormat(8, 7, 5, 6)
    assert fmt.n_action_tokens == 56
    assert fmt.length == 58
    with pytest.raises(dataclasses.FrozenInstanceError):
        fmt.chunk_size = 4  # type: ignore[misc]


@pytest.mark.parametrize(
    ("args", "exc", "pattern"),
    [
        ((0, 7, 1, 2), ValueError, ">= 1"),
        ((8, 0, 1, 2), ValueError, ">= 1"),
        ((8, 7, 3, 3), ValueError, "must differ"),
        ((8, 7, -1, 2), ValueError, "non-negative"),
        ((8.0, 7, 1, 2), TypeError, "chunk_size must be an int"),
    ],
)
def test_format_validation(args, exc, pattern) -> None:
    with pytest.raises(exc, match=pattern):
        ChunkFormat(*args)


def test_framing_tokens_must_not_be_action_ids() -> None:
    fmt = ChunkFormat(3, 2, begin_token_id=VOCAB - 1, end_token_id=END)
    with pytest.raises(ValueError, match="begin_token_id=31999 is an action id"):
        encode_chunk(A, TOK, fmt)
    with pytest.raises(ValueError, match="is an action id"):
        parse_chunk(_ids(), TOK, fmt)


# --- encoding --------------------------------------------------------------------------------------


def test_encode_layout_is_time_major() -> None:
    ids = _ids()
    assert ids.dtype == np.int64
    assert ids.shape == (FMT.length,) == (8,)
    assert ids[0] == BEGIN
    assert ids[-1] == END
    for t in range(3):
        for d in range(2):
            assert ids[1 + t * 2 + d] == int(TOK.encode(A[t, d]))
    # -1 -> 31999, +1 -> 31744 (OpenVLA numerics), so the first action's tokens are known exactly.
    assert ids[1:3].tolist() == [31999, 31744]


def test_encode_batch_matches_rows() -> None:
    rng = np.random.default_rng(0)
    batch = rng.uniform(-1, 1, size=(4, 3, 2))
    ids = encode_chunk(batch, TOK, FMT)
    assert ids.shape == (4, 8)
    for b in range(4):
        np.testing.assert_array_equal(ids[b], encode_chunk(batch[b], TOK, FMT))
    np.testing.assert_array_equal(FMT.encode(batch, TOK), ids)


@pytest.mark.parametrize("shape", [(2, 3), (3, 3), (6,), (1, 1, 3, 2)])
def test_encode_shape_errors(shape) -> None:
    with pytest.raises(ValueError, match=r"\[3, 2\]"):
        encode_chunk(np.zeros(shape), TOK, FMT)


# --- round trip ------------------------------------------------------------------------------------


@SETTINGS
@given(
    m=st.integers(1, 6),
    d=st.integers(1, 7),
    data=st.data(),
    with_begin=st.booleans(),
)
def test_round_trip_within_half_bin(m, d, data, with_begin) -> None:
    fmt = ChunkFormat(m, d, BEGIN, END)
    a = data.draw(hnp.arrays(np.float64, (m, d), elements=st.floats(-1.5, 1.5)))
    ids = encode_chunk(a, TOK, fmt)
    assert ids.shape == (m * d + 2,)
    got = parse_chunk(ids if with_begin else ids[1:], TOK, fmt)
    assert got.shape == (m, d)
    assert (np.abs(got - np.clip(a, -1, 1)) <= TOK.bin_width / 2 + 1e-12).all()
    np.testing.assert_array_equal(got, TOK.decode(TOK.encode(a)))


def test_parse_accepts_lists_and_method() -> None:
    got = FMT.parse(_ids().tolist(), TOK)
    np.testing.assert_array_equal(got, TOK.decode(TOK.encode(A)))


# --- malformed sequences ---------------------------------------------------------------------------


def test_empty_sequence() -> None:
    _raises(np.array([], dtype=np.int64), "empty", "empty sequence", "8 tokens")


def test_truncated_missing_end() -> None:
    ids = _ids()[:-1]  # generation stopped before the end token
    err = _raises(ids, "missing_end", "missing end token 32002", "position 7", "allow >= 8 new tokens")
    assert err.position is None
    _raises(_ids()[:4], "missing_end", "not among the 4 tokens")
    _raises(_ids()[1:-1], "missing_end", "position 6")  # no begin: the end is due one position earlier


def test_end_too_early_is_wrong_length() -> None:
    ids = np.concatenate([_ids()[:5], [END]])
    err = _raises(ids, "wrong_length", "end token 32002 at position 5 but expected at 7", "4 action tokens")
    assert err.position == 5


def test_too_many_action_tokens() -> None:
    ids = np.concatenate([_ids()[:-1], [31900, END]])
    err = _raises(ids, "wrong_length", "at position 8 but expected at 7", "7 action tokens", "3x2=6")
    assert err.position == 8


def test_tokens_after_end() -> None:
    ids = np.concatenate([_ids(), [2, 2]])
    err = _raises(ids, "wrong_length", "2 unexpected token(s) after the end token", "id 2 at position 8")
    assert err.position == 8


@pytest.mark.parametrize("pos", [1, 4, 6])
def test_non_action_id_position(pos) -> None:
    ids = _ids().copy()
    ids[pos] = 42
    t, d = divmod(pos - 1, 2)
    expected = f"non-action id 42 at position {pos} (action {t}, dim {d})"
    err = _raises(ids, "non_action_id", expected, "31744..31999")
    assert err.position == pos


def test_non_action_id_position_without_begin() -> None:
    ids = _ids()[1:].copy()
    ids[2] = VOCAB  # just above the action range
    err = _raises(ids, "non_action_id", "non-action id 32000 at position 2 (action 1, dim 0)")
    assert err.position == 2


def test_second_begin_token_inside_chunk() -> None:
    ids = _ids().copy()
    ids[3] = BEGIN
    _raises(ids, "non_action_id", "non-action id 32001 at position 3")


def test_several_non_action_ids_counted() -> None:
    ids = _ids().copy()
    ids[[2, 3, 5]] = 7
    _raises(ids, "non_action_id", "position 2", "2 more non-action id(s)")


def test_non_strict_parse_marks_nan() -> None:
    ids = _ids().copy()
    ids[4] = 42  # action 1, dim 1
    got = parse_chunk(ids, TOK, FMT, strict=False)
    expected = TOK.decode(TOK.encode(A))
    assert np.isnan(got).tolist() == [[False, False], [False, True], [False, False]]
    np.testing.assert_array_equal(got[~np.isnan(got)], expected[~np.isnan(got)])
    assert np.isnan(parse_chunk(_ids()[:-1], TOK, FMT, strict=False)).all()


def test_rejects_non_integer_ids() -> None:
    with pytest.raises(TypeError, match="integer ids"):
        parse_chunk(_ids().astype(np.float64), TOK, FMT)
    with pytest.raises(TypeError, match="1-D"):
        parse_chunk(_ids()[None], TOK, FMT)


# --- batched parsing -------------------------------------------------------------------------------


def _batch() -> np.ndarray:
    rng = np.random.default_rng(1)
    return rng.uniform(-1, 1, size=(3, 3, 2))


def test_parse_chunks_strict_ok() -> None:
    a = _batch()
    got = parse_chunks(encode_chunk(a, TOK, FMT), TOK, FMT)
    assert isinstance(got, np.ndarray)
    np.testing.assert_array_equal(got, TOK.decode(TOK.encode(a)))


def test_parse_chunks_strict_names_row() -> None:
    ids = encode_chunk(_batch(), TOK, FMT)
    ids[1, 3] = 9
    with pytest.raises(MalformedChunkError, match=r"row 1: non-action id 9 at position 3") as info:
        parse_chunks(ids, TOK, FMT)
    assert info.value.reason == "non_action_id"


def test_parse_chunks_non_strict_validity() -> None:
    a = _batch()
    ids = encode_chunk(a, TOK, FMT)
    ids[1, 3] = 9
    ids[2, -1] = 5  # end token replaced
    out = parse_chunks(ids, TOK, FMT, strict=False)
    assert isinstance(out, ParsedChunks)
    actions, valid, errors = out
    assert valid.tolist() == [True, False, False]
    assert errors[0] is None
    assert "non-action id 9 at position 3" in errors[1]
    assert "missing end token" in errors[2]
    np.testing.assert_array_equal(actions[0], TOK.decode(TOK.encode(a[0])))
    assert int(np.isnan(actions[1]).sum()) == 1
    assert np.isnan(actions[2]).all()


def test_parse_chunks_ragged_and_padding() -> None:
    a = _batch()
    ids = encode_chunk(a, TOK, FMT)
    pad = 0
    rows = [ids[0].tolist(), [*ids[1, 1:].tolist(), pad, pad], [*ids[2].tolist(), pad]]
    got = parse_chunks(rows, TOK, FMT, pad_token_id=pad)
    np.testing.assert_array_equal(got, TOK.decode(TOK.encode(a)))
    with pytest.raises(MalformedChunkError, match="row 1: wrong length"):
        parse_chunks(rows, TOK, FMT)  # without pad stripping the padding is an error


def test_parse_chunks_bad_pad_and_shape() -> None:
    ids = encode_chunk(_batch(), TOK, FMT)
    with pytest.raises(ValueError, match="pad_token_id"):
        parse_chunks(ids, TOK, FMT, pad_token_id=END)
    with pytest.raises(ValueError, match="pad_token_id"):
        parse_chunks(ids, TOK, FMT, pad_token_id=VOCAB - 3)
    with pytest.raises(ValueError, match="2-D"):
        parse_chunks(ids[0], TOK, FMT)


def test_parse_chunks_empty_batch() -> None:
    out = parse_chunks(np.zeros((0, 8), dtype=np.int64), TOK, FMT, strict=False)
    assert out.actions.shape == (0, 3, 2)
    assert out.valid.shape == (0,)


# --- training labels -------------------------------------------------------------------------------


def test_training_labels_mask_prompt() -> None:
    prompt = np.array([1, 15, 27, 99])
    seq = np.concatenate([prompt, _ids()])
    labels = training_labels(seq, prompt_length=len(prompt))
    assert labels.dtype == np.int64
    assert labels[:4].tolist() == [IGNORE_INDEX] * 4 == [-100] * 4
    np.testing.assert_array_equal(labels[4:], _ids())
    assert seq[0] == 1  # input not modified
    np.testing.assert_array_equal(training_labels(seq), seq)


def test_training_labels_batch_per_row_and_padding() -> None:
    seq = np.array([[5, 6, 7, 8, 9], [5, 6, 7, 8, 0]])
    att = np.array([[1, 1, 1, 1, 1], [1, 1, 1, 1, 0]])
    labels = training_labels(seq, prompt_length=[2, 3], attention_mask=att)
    assert labels.tolist() == [[-100, -100, 7, 8, 9], [-100, -100, -100, 8, -100]]
    assert training_labels(seq, prompt_length=1, ignore_index=-1)[:, 0].tolist() == [-1, -1]


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        ({"prompt_length": 6}, "within"),
        ({"prompt_length": -1}, "within"),
        ({"prompt_length": [1, 2, 3]}, "one int per row"),
        ({"attention_mask": np.ones((2, 4))}, "attention_mask shape"),
    ],
)
def test_training_labels_validation(kwargs, pattern) -> None:
    with pytest.raises(ValueError, match=pattern):
        training_labels(np.zeros((2, 5), dtype=np.int64), **kwargs)
