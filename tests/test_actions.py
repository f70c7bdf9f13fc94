"""Tests for pdvla_generate.actions: OpenVLA-exact binning and dataset-statistics normalisation."""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from pdvla_generate import actions as actions_mod
from pdvla_generate.actions import ActionNormalizer, ActionTokenizer

SETTINGS = settings(max_examples=40, deadline=None)

# (vocab_size, n_bins, low, high): OpenVLA's Llama-2 setup plus odd/asymmetric variants.
CONFIGS = [(32000, 256, -1.0, 1.0), (32064, 255, -1.0, 1.0), (1000, 7, -0.5, 2.0), (50, 2, -1.0, 1.0)]


# --- independent references -------------------------------------------------------------------------


def ref_encode(a: np.ndarray, vocab: int, n: int, low: float, high: float) -> np.ndarray:
    """OpenVLA's formula, written out here."""
    edges = np.linspace(low, high, n)
    return vocab - np.digitize(np.clip(a, low, high), edges)


def ref_decode(ids: np.ndarray, vocab: int, n: int, low: float, high: float) -> np.ndarray:
    edges = np.linspace(low, high, n)
    centers = (edges[:-1] + edges[1:]) / 2
    return centers[np.clip(vocab - ids - 1, 0, n - 2)]


def brute_encode_scalar(x: float, vocab: int, n: int, low: float, high: float) -> int:
    """Same semantics by counting edges <= x (no digitize), to catch a shared-formula mistake."""
    edges = np.linspace(low, high, n)
    x = min(max(x, low), high)
    return vocab - sum(1 for e in edges if e <= x)


finite_or_wide = st.floats(min_value=-5.0, max_value=5.0, allow_nan=False, width=64)


# --- ActionTokenizer: OpenVLA numerics -------------------------------------------------------------


@pytest.mark.parametrize("cfg", CONFIGS)
@SETTINGS
@given(data=st.data())
def test_encode_decode_match_openvla_reference(cfg, data) -> None:
    vocab, n, low, high = cfg
    tok = ActionTokenizer(vocab, n, low, high)
    shape = data.draw(hnp.array_shapes(min_dims=1, max_dims=3, max_side=5))
    a = data.draw(hnp.arrays(np.float64, shape, elements=finite_or_wide))
    ids = tok.encode(a)
    assert ids.dtype == np.int64
    assert ids.shape == a.shape
    np.testing.assert_array_equal(ids, ref_encode(a, vocab, n, low, high))
    flat = a.reshape(-1)
    brute = [brute_encode_scalar(float(x), vocab, n, low, high) for x in flat]
    assert ids.reshape(-1).tolist() == brute
    np.testing.assert_array_equal(tok.decode(ids), ref_decode(ids, vocab, n, low, high))


@pytest.mark.parametrize("cfg", CONFIGS)
def test_decode_every_action_id_matches_reference(cfg) -> None:
    vocab, n, low, high = cfg
    tok = ActionTokenizer(vocab, n, low, high)
    ids = np.arange(vocab - n, vocab)
    np.testing.assert_array_equal(tok.decode(ids), ref_decode(ids, vocab, n, low, high))


def test_float32_input_matches_reference() -> None:
    rng = np.random.default_rng(0)
    a = rng.uniform(-1.3, 1.3, size=(64, 7)).astype(np.float32)
    tok = ActionTokenizer(32000)
    np.testing.assert_array_equal(tok.encode(a), ref_encode(a, 32000, 256, -1.0, 1.0))


def test_boundaries_and_out_of_range_values() -> None:
    tok = ActionTokenizer(32000, 256)
    got = tok.encode(np.array([-1.0, 1.0, -7.0, 7.0, -np.inf, np.inf, 0.0]))
    # -1 is the first edge -> digitize 1 -> id 31999; +1 is the last edge -> digitize 256 -> id 31744.
    assert got.tolist() == [31999, 31744, 31999, 31744, 31999, 31744, 32000 - 128]
    assert tok.decode(np.array([31999]))[0] == pytest.approx(-1.0 + 1.0 / 255)
    # The top edge has no bin of its own: it decodes to the last centre, like OpenVLA.
    assert tok.decode(np.array([31744]))[0] == pytest.approx(1.0 - 1.0 / 255)
    assert tok.decode(np.array([31744]))[0] == tok.decode(np.array([31745]))[0]


def test_scalar_and_list_inputs() -> None:
    tok = ActionTokenizer(32000)
    assert tok.encode(0.5).shape == ()
    assert int(tok.encode(0.5)) == int(ref_encode(np.array(0.5), 32000, 256, -1, 1))
    assert tok.encode([[0.0, 1.0]]).shape == (1, 2)


def test_encode_rejects_nan_with_position() -> None:
    tok = ActionTokenizer(32000)
    with pytest.raises(ValueError, match=r"NaN.*\[\[1, 2\]\]"):
        tok.encode(np.array([[0.0, 0.1, 0.2], [0.3, 0.4, np.nan]]))


@pytest.mark.parametrize("cfg", CONFIGS)
@SETTINGS
@given(data=st.data())
def test_round_trip_within_half_bin(cfg, data) -> None:
    vocab, n, low, high = cfg
    tok = ActionTokenizer(vocab, n, low, high)
    a = data.draw(hnp.arrays(np.float64, (6, 3), elements=finite_or_wide))
    err = np.abs(tok.decode(tok.encode(a)) - np.clip(a, low, high))
    assert tok.bin_width == pytest.approx((high - low) / (n - 1))
    assert (err <= tok.bin_width / 2 + 1e-12).all()


# --- action ids ------------------------------------------------------------------------------------


def test_action_token_ids_are_the_top_n_bins() -> None:
    tok = ActionTokenizer(1000, 16)
    ids = np.asarray(tok.action_token_ids)
    assert ids.tolist() == list(range(984, 1000))
    assert tok.first_action_id == 984
    rng = np.random.default_rng(1)
    produced = set(tok.encode(rng.uniform(-1.5, 1.5, size=20000)).tolist())
    assert produced == set(ids.tolist())


def test_is_action_id() -> None:
    tok = ActionTokenizer(1000, 16)
    got = tok.is_action_id(np.array([[0, 983, 984], [999, 1000, -1]]))
    assert got.dtype == np.bool_
    assert got.tolist() == [[False, False, True], [True, False, False]]
    assert bool(tok.is_action_id(990)) is True


def test_decode_strict_names_positions_and_fix() -> None:
    tok = ActionTokenizer(1000, 16)
    ids = np.array([[990, 5, 991], [1000, 992, 993]])
    with pytest.raises(ValueError, match="not action tokens") as info:
        tok.decode(ids)
    msg = str(info.value)
    assert "2 id(s)" in msg
    assert "position (0, 1): id 5" in msg
    assert "position (1, 0): id 1000" in msg
    assert "984..999" in msg
    assert "strict=False" in msg


def test_decode_strict_1d_positions_and_truncation() -> None:
    tok = ActionTokenizer(1000, 16)
    ids = np.full(20, 7)
    with pytest.raises(ValueError, match=r"position 0: id 7.*and 12 more"):
        tok.decode(ids)


def test_decode_non_strict_gives_nan_at_bad_positions() -> None:
    tok = ActionTokenizer(1000, 16)
    ids = np.array([990, 5, 999, 1000])
    out = tok.decode(ids, strict=False)
    assert np.isnan(out).tolist() == [False, True, False, True]
    np.testing.assert_array_equal(out[[0, 2]], ref_decode(ids[[0, 2]], 1000, 16, -1.0, 1.0))


def test_decode_rejects_float_ids() -> None:
    tok = ActionTokenizer(1000, 16)
    with pytest.raises(TypeError, match="integer"):
        tok.decode(np.array([990.0]))


def test_decode_empty() -> None:
    tok = ActionTokenizer(1000, 16)
    assert tok.decode(np.array([], dtype=np.int64)).shape == (0,)


# --- zero bin --------------------------------------------------------------------------------------


def test_zero_bin_snaps_odd_bins() -> None:
    plain = ActionTokenizer(32064, 255)
    snapped = ActionTokenizer(32064, 255, zero_bin=True)
    zid = plain.encode(0.0)
    assert plain.decode(zid) != 0.0  # with an odd bin count 0 is an edge, never a centre
    assert snapped.decode(zid) == 0.0
    others = np.setdiff1d(plain.action_token_ids, [int(zid)])
    np.testing.assert_array_equal(snapped.decode(others), plain.decode(others))
    # Exactly one centre differs.
    assert int((snapped.bin_centers != plain.bin_centers).sum()) == 1


@pytest.mark.parametrize("cfg", [(32000, 256, -1.0, 1.0), (1000, 10, -0.3, 1.7), (1000, 7, -1.0, 0.0)])
def test_zero_bin_decodes_zero_exactly(cfg) -> None:
    vocab, n, low, high = cfg
    tok = ActionTokenizer(vocab, n, low, high, zero_bin=True)
    assert tok.decode(tok.encode(np.zeros(3))).tolist() == [0.0, 0.0, 0.0]
    a = np.linspace(low, high, 101)
    # Snapping moves one centre inside its own bin, so the error stays below one bin width.
    assert (np.abs(tok.decode(tok.encode(a)) - a) < tok.bin_width).all()


def test_zero_bin_requires_zero_in_range() -> None:
    with pytest.raises(ValueError, match="0 inside"):
        ActionTokenizer(1000, 16, low=0.5, high=1.0, zero_bin=True)


# --- constructor validation ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "exc", "pattern"),
    [
        ({"vocab_size": 1000, "n_bins": 1}, ValueError, "n_bins must be >= 2"),
        ({"vocab_size": 256, "n_bins": 256}, ValueError, "smaller than vocab_size"),
        ({"vocab_size": 1000, "low": 1.0, "high": 1.0}, ValueError, "low must be < high"),
        ({"vocab_size": 1000, "low": 1.0, "high": -1.0}, ValueError, "low must be < high"),
        ({"vocab_size": 1000, "high": float("nan")}, ValueError, "finite"),
        ({"vocab_size": 1000.0}, TypeError, "vocab_size must be an int"),
        ({"vocab_size": 1000, "n_bins": True}, TypeError, "n_bins must be an int"),
    ],
)
def test_constructor_validation(kwargs, exc, pattern) -> None:
    with pytest.raises(exc, match=pattern):
        ActionTokenizer(**kwargs)


def test_tables_are_read_only() -> None:
    tok = ActionTokenizer(1000, 16)
    with pytest.raises(ValueError, match="read-only"):
        tok.bin_centers[0] = 5.0


# --- ActionNormalizer ------------------------------------------------------------------------------


def _data(seed: int = 0, n: int = 500) -> np.ndarray:
    rng = np.random.default_rng(seed)
    scale = np.array([0.1, 2.0, 5.0, 0.01])
    offset = np.array([0.0, -3.0, 10.0, 0.5])
    return rng.normal(size=(n, 4)) * scale + offset


def test_from_data_statistics() -> None:
    data = _data()
    norm = ActionNormalizer.from_data(data)
    np.testing.assert_allclose(norm.stats["q01"], np.quantile(data, 0.01, axis=0))
    np.testing.assert_allclose(norm.stats["q99"], np.quantile(data, 0.99, axis=0))
    np.testing.assert_allclose(norm.stats["mean"], data.mean(axis=0))
    np.testing.assert_allclose(norm.stats["std"], data.std(axis=0))
    np.testing.assert_array_equal(norm.stats["min"], data.min(axis=0))
    np.testing.assert_array_equal(norm.stats["max"], data.max(axis=0))
    assert norm.action_dim == 4
    assert norm.mask.tolist() == [True] * 4


def test_q99_maps_quantiles_to_unit_range_and_clips() -> None:
    norm = ActionNormalizer.from_stats({"q01": [0.0, -2.0], "q99": [4.0, 2.0]})
    x = norm.normalize(np.array([[0.0, -2.0], [4.0, 2.0], [2.0, 0.0], [1.0, 1.0], [100.0, -100.0]]))
    np.testing.assert_allclose(x, [[-1, -1], [1, 1], [0, 0], [-0.5, 0.5], [1, -1]])
    # OpenVLA's unnormalisation formula, written independently.
    y = np.array([[-1.0, 0.25], [0.5, 1.0]])
    q01, q99 = np.array([0.0, -2.0]), np.array([4.0, 2.0])
    np.testing.assert_allclose(norm.unnormalize(y), 0.5 * (y + 1) * (q99 - q01) + q01)


@SETTINGS
@given(u=hnp.arrays(np.float64, (5, 4), elements=st.floats(0.0, 1.0)))
def test_q99_round_trip_inside_range(u) -> None:
    norm = ActionNormalizer.from_data(_data())
    q01, q99 = norm.stats["q01"], norm.stats["q99"]
    a = q01 + u * (q99 - q01)
    np.testing.assert_allclose(norm.unnormalize(norm.normalize(a)), a, rtol=1e-12, atol=1e-12)
    assert (np.abs(norm.normalize(a)) <= 1.0).all()


@SETTINGS
@given(a=hnp.arrays(np.float64, (3, 5, 4), elements=st.floats(-50.0, 50.0)))
def test_mean_std_round_trip(a) -> None:
    norm = ActionNormalizer.from_data(_data(), mode="mean_std")
    x = norm.normalize(a)
    np.testing.assert_allclose(x, (a - norm.stats["mean"]) / norm.stats["std"])
    np.testing.assert_allclose(norm.unnormalize(x), a, rtol=1e-12, atol=1e-10)


def test_mean_std_standardises_data() -> None:
    data = _data(3)
    x = ActionNormalizer.from_data(data, mode="mean_std").normalize(data)
    np.testing.assert_allclose(x.mean(axis=0), 0.0, atol=1e-12)
    np.testing.assert_allclose(x.std(axis=0), 1.0, atol=1e-12)


@pytest.mark.parametrize("mode", ["q99", "mean_std"])
def test_mask_leaves_dimensions_untouched(mode) -> None:
    data = _data()
    mask = np.array([True, False, True, False])
    norm = ActionNormalizer.from_data(data, mode=mode, mask=mask)
    full = ActionNormalizer.from_data(data, mode=mode)
    a = data[:10]
    x = norm.normalize(a)
    np.testing.assert_array_equal(x[:, ~mask], a[:, ~mask])
    np.testing.assert_array_equal(x[:, mask], full.normalize(a)[:, mask])
    np.testing.assert_array_equal(norm.unnormalize(x)[:, ~mask], a[:, ~mask])
    np.testing.assert_allclose(norm.unnormalize(x)[:, mask], a[:, mask], rtol=1e-12)


@pytest.mark.parametrize("mode", ["q99", "mean_std"])
def test_zero_range_dimension(mode) -> None:
    data = _data()
    data[:, 2] = 0.25  # a constant dimension: q01 == q99 and std == 0
    with warnings.catch_warnings(), np.errstate(all="raise"):
        warnings.simplefilter("error")
        norm = ActionNormalizer.from_data(data, mode=mode)
        x = norm.normalize(data)
        back = norm.unnormalize(x)
    assert np.isfinite(x).all()
    np.testing.assert_array_equal(x[:, 2], 0.0)
    np.testing.assert_array_equal(back[:, 2], 0.25)
    assert np.isfinite(back).all()


def test_from_stats_openvla_layout_and_mask() -> None:
    stats = {
        "action": {
            "q01": [-1.0, 0.0],
            "q99": [1.0, 1.0],
            "mean": [0.0, 0.5],
            "std": [0.5, 0.5],
            "mask": [True, False],
        }
    }
    norm = ActionNormalizer.from_stats(stats)
    assert norm.mask.tolist() == [True, False]
    assert norm.normalize(np.array([0.5, 0.7])).tolist() == [0.5, 0.7]
    override = ActionNormalizer.from_stats(stats, mask=np.array([False, True]))
    assert override.mask.tolist() == [False, True]
    by_std = ActionNormalizer.from_stats(stats, mode="mean_std")
    assert by_std.normalize(np.array([0.5, 1.0])).tolist() == [1.0, 1.0]


@pytest.mark.parametrize(
    ("stats", "kwargs", "pattern"),
    [
        ({"mean": [0.0], "std": [1.0]}, {}, "missing"),
        ({"q01": [0.0], "q99": [1.0]}, {"mode": "mean_std"}, "missing"),
        ({"q01": [0.0, 1.0], "q99": [1.0]}, {}, "same length"),
        ({"q01": [2.0], "q99": [1.0]}, {}, "q01 <= q99"),
        ({"mean": [0.0], "std": [-1.0]}, {"mode": "mean_std"}, "std"),
        ({"q01": [np.nan], "q99": [1.0]}, {}, "finite"),
        ({"q01": [0.0], "q99": [1.0]}, {"mode": "minmax"}, "mode must be"),
        ({"q01": [[0.0]], "q99": [[1.0]]}, {}, "1-D"),
    ],
)
def test_from_stats_validation(stats, kwargs, pattern) -> None:
    with pytest.raises(ValueError, match=pattern):
        ActionNormalizer.from_stats(stats, **kwargs)


def test_bad_mask_and_shapes() -> None:
    with pytest.raises(TypeError, match="booleans"):
        ActionNormalizer.from_data(_data(), mask=[1, 0, 1, 1])
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        ActionNormalizer.from_data(_data(), mask=np.array([True, False]))
    norm = ActionNormalizer.from_data(_data())
    with pytest.raises(ValueError, match=r"\[\.\.\., 4\]"):
        norm.normalize(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="NaN or inf"):
        ActionNormalizer.from_data(np.array([[0.0, np.nan]]))
    with pytest.raises(ValueError, match=r"\[N, D\]"):
        ActionNormalizer.from_data(np.zeros(5))


@pytest.mark.parametrize("mode", ["q99", "mean_std"])
def test_dict_round_trip_is_json_and_exact(mode) -> None:
    norm = ActionNormalizer.from_data(_data(), mode=mode, mask=np.array([True, True, False, True]))
    d = json.loads(json.dumps(norm.to_dict()))
    back = ActionNormalizer.from_dict(d)
    assert back.mode == mode
    assert back.mask.tolist() == norm.mask.tolist()
    for key, value in norm.stats.items():
        np.testing.assert_array_equal(back.stats[key], value)
    a = _data(5, 20)
    np.testing.assert_array_equal(back.normalize(a), norm.normalize(a))


def test_from_dict_rejects_foreign_dicts() -> None:
    d = ActionNormalizer.from_data(_data()).to_dict()
    with pytest.raises(ValueError, match="not an ActionNormalizer"):
        ActionNormalizer.from_dict({**d, "format": "something"})
    with pytest.raises(ValueError, match="version"):
        ActionNormalizer.from_dict({**d, "version": 99})


def test_save_load_round_trip(tmp_path: Path) -> None:
    norm = ActionNormalizer.from_data(_data(), mode="mean_std", mask=np.array([True, False, True, True]))
    path = tmp_path / "norm.json"
    norm.save(path)
    assert json.loads(path.read_text())["mode"] == "mean_std"
    back = ActionNormalizer.load(str(path))
    np.testing.assert_array_equal(back.normalize(_data(1, 7)), norm.normalize(_data(1, 7)))
    assert sorted(os.listdir(tmp_path)) == ["norm.json"]


def test_save_serialisation_failure_leaves_nothing(tmp_path: Path, monkeypatch) -> None:
    path = tmp_path / "norm.json"
    old = ActionNormalizer.from_stats({"q01": [0.0], "q99": [1.0]})
    old.save(path)
    before = path.read_text()
    new = ActionNormalizer.from_stats({"q01": [0.0], "q99": [2.0]})
    monkeypatch.setattr(new, "to_dict", lambda: {"stats": {"q01": [float("nan")]}})
    with pytest.raises(ValueError, match="JSON compliant"):
        new.save(path)
    assert path.read_text() == before
    assert sorted(os.listdir(tmp_path)) == ["norm.json"]


def test_save_write_failure_removes_temp_file(tmp_path: Path, monkeypatch) -> None:
    path = tmp_path / "norm.json"
    old = ActionNormalizer.from_stats({"q01": [0.0], "q99": [1.0]})
    old.save(path)
    before = path.read_text()
    seen: list[str] = []

    def failing_replace(src, dst):
        seen.append(os.fspath(src))
        assert Path(src).parent == tmp_path  # the temp file sits beside the target
        assert Path(src).read_text().startswith("{")  # and is complete before the rename
        raise OSError("disk full")

    monkeypatch.setattr(actions_mod.os, "replace", failing_replace)
    with pytest.raises(OSError, match="disk full"):
        ActionNormalizer.from_stats({"q01": [0.0], "q99": [3.0]}).save(path)
    assert len(seen) == 1
    assert path.read_text() == before
    assert sorted(os.listdir(tmp_path)) == ["norm.json"]
