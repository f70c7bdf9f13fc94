"""Jacobi decoding returns transformers' own greedy output, token for token."""

from __future__ import annotations

import pytest
import torch
import transformers
from helpers import NearAnswer, answer_of, ar_and_jacobi, expected_commits, first_index, inputs, model, same
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import pdvla_generate as pg
from pdvla_generate.tiny import ARCHITECTURES, EOS_TOKEN_ID, constant_logits_model

TEXT = ("llama", "gpt2", "qwen2", "gemma", "mistral")
MULTIMODAL = tuple(a for a in ARCHITECTURES if a not in TEXT)
HORIZONS = (1, 2, 7, 16, 37, 50)


@pytest.mark.parametrize("arch", ARCHITECTURES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_equal_to_greedy_for_every_horizon(arch, dtype):
    if arch == "paligemma" and dtype == torch.float64 and transformers.__version__.startswith("4."):
        pytest.xfail("known gap: PaliGemma float64 on transformers 4.x diverges after some tokens; float32 is exact")
    m = model(arch, dtype)
    for seed in range(2):
        kwargs = inputs(m, seed=seed)
        for horizon in HORIZONS:
            ar, jac = ar_and_jacobi(m, kwargs, max_new_tokens=37, horizon=horizon, seed=seed)
            assert same(ar, jac), (arch, dtype, seed, horizon)
            new = jac.sequences.shape[1] - kwargs["input_ids"].shape[1]
            assert jac.jacobi.forward_passes <= max(0, new - 1)
            block = min(horizon, max(1, new - 1))
            assert all(it <= block for it in jac.jacobi.iterations)


@pytest.mark.parametrize("arch", ["llama", "qwen2", "paligemma"])
def test_max_new_tokens_not_a_multiple_of_the_horizon(arch):
    m = model(arch)
    kwargs = inputs(m, seed=3)
    for max_new, horizon in [(23, 7), (10, 3), (5, 16), (2, 7), (1, 7)]:
        ar, jac = ar_and_jacobi(m, kwargs, max_new_tokens=max_new, horizon=horizon)
        assert same(ar, jac), (max_new, horizon)


@pytest.mark.parametrize("arch", ["llama", "gpt2", "llava"])
def test_eos_inside_a_block(arch):
    m = model(arch)
    kwargs = inputs(m, seed=1)
    free = m.generate(**kwargs, max_new_tokens=30, do_sample=False, eos_token_id=[], pad_token_id=0)
    prompt = kwargs["input_ids"].shape[1]
    eos = int(free[0, prompt + 11])
    first = int((free[0, prompt:] == eos).nonzero()[0])
    for horizon in (4, 16, 30):
        ar, jac = ar_and_jacobi(m, kwargs, max_new_tokens=30, horizon=horizon, eos_token_id=eos)
        assert same(ar, jac), horizon
        assert jac.sequences.shape[1] == prompt + first + 1, "generation must stop at the first EOS"


@pytest.mark.parametrize("arch", ["llama", "gpt2", "qwen2", "mistral", "llava", "paligemma"])
def test_batch_with_left_padding(arch):
    m = model(arch)
    kwargs = inputs(m, seed=5, batch_size=3, prompt_len=9, padding=True)
    assert (kwargs["attention_mask"] == 0).any()
    for horizon in (1, 7, 37):
        ar, jac = ar_and_jacobi(m, kwargs, max_new_tokens=37, horizon=horizon)
        assert same(ar, jac), horizon


def test_batch_rows_that_finish_early_are_padded_like_greedy():
    m = model("llama")
    kwargs = inputs(m, seed=7, batch_size=4, prompt_len=6, padding=True)
    free = m.generate(**kwargs, max_new_tokens=25, do_sample=False, eos_token_id=[], pad_token_id=0)
    eos = int(free[1, kwargs["input_ids"].shape[1] + 5])
    ar, jac = ar_and_jacobi(m, kwargs, max_new_tokens=25, horizon=25, eos_token_id=eos)
    assert same(ar, jac)
    assert (jac.sequences[:, kwargs["input_ids"].shape[1] :] == 0).any(), "some row should have been padded"


@pytest.mark.parametrize("arch", ["llama", "qwen2"])
def test_prompt_given_as_inputs_embeds(arch):
    m = model(arch)
    kwargs = inputs(m, seed=2)
    embeds = m.get_input_embeddings()(kwargs["input_ids"])
    kw = {"inputs_embeds": embeds, "attention_mask": kwargs["attention_mask"]}
    for horizon in (1, 7, 37):
        ar, jac = ar_and_jacobi(m, kw, max_new_tokens=30, horizon=horizon)
        assert same(ar, jac), horizon


def test_constant_logits_converge_in_one_or_two_passes():
    m = pg.enable(constant_logits_model("llama"))
    kwargs = inputs(m, seed=0)
    ar, jac = ar_and_jacobi(m, kwargs, max_new_tokens=37, horizon=37, init="random")
    assert same(ar, jac)
    assert jac.jacobi.forward_passes <= 2, jac.jacobi
    assert max(jac.jacobi.accepted_per_iteration) >= 34, "one pass must commit nearly the whole block"


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 10_000),
    prompt_len=st.integers(1, 12),
    max_new=st.integers(1, 40),
    horizon=st.integers(1, 45),
    init=st.sampled_from(["random", "pad", "repeat"]),
)
def test_property_equal_to_greedy(seed, prompt_len, max_new, horizon, init):
    m = model("qwen2")
    kwargs = inputs(m, seed=seed, prompt_len=prompt_len)
    ar, jac = ar_and_jacobi(m, kwargs, max_new_tokens=max_new, horizon=horizon, init=init, seed=seed)
    assert same(ar, jac)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 10_000),
    batch=st.integers(1, 3),
    max_new=st.integers(2, 30),
    horizon=st.integers(1, 32),
    wrong=st.lists(st.lists(st.integers(1, 29), max_size=4), min_size=3, max_size=3),
)
def test_property_several_tokens_per_pass(seed, batch, max_new, horizon, wrong):
    """Guesses right but for a few cells per row: each pass commits through the next wrong cell, exactly."""
    m = model("llama")
    kwargs = inputs(m, seed=seed, batch_size=batch, padding=batch > 1)
    prompt = kwargs["input_ids"].shape[1]
    common = {"max_new_tokens": max_new, "do_sample": False, "return_dict_in_generate": True}
    ar = m.generate(**kwargs, **common)
    cells = [[c for c in row if c < max_new] for row in wrong[:batch]]
    ends = first_index(ar.sequences[:, prompt:], EOS_TOKEN_ID)
    expected = expected_commits(cells, max_new, horizon, ends)
    assume(bool(expected) and max(expected) > 1)  # one token per pass (or none) belongs to the tests above
    oracle = NearAnswer(answer_of(ar, prompt, max_new), prompt, cells, m.config.vocab_size)
    jac = m.generate(
        **kwargs, **common, decoding="jacobi", horizon=horizon, init=oracle.init, refine=oracle.refine, per_row=False
    )  # the joint batch (row by row: tests/test_rows.py)
    assert same(ar, jac)
    assert jac.jacobi.accepted_per_iteration == expected
