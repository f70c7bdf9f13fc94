"""The exactness tests can fail: planted bugs are caught, caches hold no stale entry, bf16 only flips near ties."""

from __future__ import annotations

import pytest
import torch
from helpers import ar_and_jacobi, inputs, model, same

import pdvla_generate as pg
import pdvla_generate.jacobi as jacobi_module
from pdvla_generate import compat
from pdvla_generate.cache import rollback


def _differs(m, seed: int, horizon: int) -> bool:
    """Jacobi's output is not greedy's, or decoding broke (a stale cache can make 4.x masks the wrong size)."""
    try:
        return not same(*ar_and_jacobi(m, inputs(m, seed=seed), max_new_tokens=37, horizon=horizon))
    except (RuntimeError, pg.UnsupportedModelError):
        return True


def _mismatches(arch: str, seeds=range(6), horizon: int = 37) -> int:
    m = model(arch)
    return sum(_differs(m, s, horizon) for s in seeds)


VLMS = ("llava", "paligemma", "idefics3", "smolvlm")


@pytest.mark.parametrize("arch", ["llama", "gpt2", *VLMS])
def test_negative_control_wrong_positions(arch, monkeypatch):
    """Shift the window's positions by one: the comparison must catch it on most prompts."""
    original = compat.window_inputs

    def shifted(model, sequence, k, past, model_kwargs):
        inputs = original(model, sequence, k, past, model_kwargs)
        if "position_ids" in inputs and inputs["position_ids"] is not None:
            inputs["position_ids"] = inputs["position_ids"] + 1
        else:
            inputs["position_ids"] = torch.arange(past + 1, past + 1 + k).expand(sequence.shape[0], -1)
        return inputs

    monkeypatch.setattr(jacobi_module, "window_inputs", shifted)
    assert _mismatches(arch) >= 5


@pytest.mark.parametrize("arch", ["llama", "qwen2", *VLMS[1:]])
def test_negative_control_stale_cache(arch, monkeypatch):
    """Keep the rejected guesses in the cache (the bug CEED-VLA's roll-back had with in-place caches)."""
    monkeypatch.setattr(jacobi_module, "rollback", lambda cache, current, keep: cache)
    assert _mismatches(arch, horizon=16) >= 5


@pytest.mark.parametrize("arch", ["llama", *VLMS[1:]])
def test_negative_control_without_the_bug_passes(arch):
    assert _mismatches(arch) == 0


@pytest.mark.parametrize("arch", ["llama", "mistral"])
def test_returned_cache_equals_greedy_cache(arch):
    """No stale entry survives: the cache left behind is the one AR leaves, entry for entry."""
    m = model(arch)
    for horizon in (7, 37):
        ar, jac = ar_and_jacobi(m, inputs(m, seed=4), max_new_tokens=30, horizon=horizon)
        assert same(ar, jac)
        a = ar.past_key_values if hasattr(ar, "past_key_values") else ar.cache
        j = jac.past_key_values if hasattr(jac, "past_key_values") else jac.cache
        assert a.get_seq_length() == j.get_seq_length() == ar.sequences.shape[1] - 1
        for la, lj in zip(a.layers, j.layers):
            # a sliding-window layer keeps only its window in AR; compare the positions both hold
            n = min(la.keys.shape[-2], lj.keys.shape[-2])
            assert n >= min(15, a.get_seq_length())
            torch.testing.assert_close(la.keys[..., -n:, :], lj.keys[..., -n:, :], rtol=1e-4, atol=1e-5)
            torch.testing.assert_close(la.values[..., -n:, :], lj.values[..., -n:, :], rtol=1e-4, atol=1e-5)


def test_rollback_forgets_exactly_the_rejected_positions():
    m = model("llama")
    kwargs = inputs(m, seed=1)
    out = m(**kwargs, use_cache=True)
    cache = out.past_key_values if hasattr(out, "past_key_values") and out.past_key_values is not None else out.cache
    before = [layer.keys.clone() for layer in cache.layers]
    length = cache.get_seq_length()
    rollback(cache, length, length - 3)
    assert cache.get_seq_length() == length - 3
    for old, layer in zip(before, cache.layers):
        assert torch.equal(old[..., : length - 3, :], layer.keys)


def _bf16_gap_ok(logits_row: torch.Tensor, ar_token: int, jac_token: int) -> bool:
    top = logits_row.float()
    gap = float(top[ar_token] - top[jac_token])
    scale = float(top[ar_token].abs().clamp(min=1.0))
    return 0 <= gap <= 4 * scale * 2.0**-8


def test_bfloat16_mismatches_are_near_ties():
    m = model("llama", torch.bfloat16)
    checked = mismatched = 0
    for seed in range(10):
        kwargs = inputs(m, seed=seed)
        ar, jac = ar_and_jacobi(m, kwargs, max_new_tokens=30, horizon=30, output_logits=True)
        checked += 1
        if same(ar, jac):
            continue
        mismatched += 1
        prompt = kwargs["input_ids"].shape[1]
        a, j = ar.sequences[0, prompt:], jac.sequences[0, prompt:]
        n = min(len(a), len(j))
        t = int((a[:n] != j[:n]).nonzero()[0]) if (a[:n] != j[:n]).any() else n
        assert t < n, "outputs of different lengths must differ at some token"
        assert _bf16_gap_ok(ar.logits[t][0], int(a[t]), int(j[t])), f"seed {seed}: flip at {t} is not a near tie"
    assert checked == 10 and mismatched <= 8
