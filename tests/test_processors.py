"""Logits processors and stopping criteria that apply to greedy search give AR's result."""

from __future__ import annotations

import pytest
import torch
from helpers import ar_and_jacobi, inputs, model, same
from tokenizers import Tokenizer, decoders, models
from transformers import PreTrainedTokenizerFast


def _tokenizer(vocab_size: int) -> PreTrainedTokenizerFast:
    """Single letters first (so any text tokenizes), then multi-letter tokens; decoding concatenates."""
    letters = [chr(c) for c in range(ord("a"), ord("z") + 1)]
    words = letters + [f"{a}{b}" for a in letters for b in letters]
    vocab = {"<unk>": 0, **{w: i + 1 for i, w in enumerate(words[: vocab_size - 1])}}
    tok = Tokenizer(models.BPE(vocab, merges=[], unk_token="<unk>"))
    tok.decoder = decoders.Fuse()
    return PreTrainedTokenizerFast(tokenizer_object=tok, unk_token="<unk>", pad_token="<unk>")


def _free_run(m, kwargs, n=30):
    return m.generate(**kwargs, max_new_tokens=n, do_sample=False, eos_token_id=[], pad_token_id=0)


CASES = {
    "repetition_penalty": {"repetition_penalty": 1.6},
    "no_repeat_ngram_size": {"no_repeat_ngram_size": 1},
    "suppress_tokens": {"suppress_tokens": list(range(3, 200))},
    "min_new_tokens": {"min_new_tokens": 20},
    "forced_eos_token_id": {"forced_eos_token_id": 7},
}


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("horizon", [5, 30])
def test_logits_processors(case, horizon):
    m = model("llama")
    kwargs = inputs(m, seed=11)
    options = dict(CASES[case])
    if case == "min_new_tokens":
        prompt = kwargs["input_ids"].shape[1]
        options["eos_token_id"] = int(_free_run(m, kwargs)[0, prompt + 4])  # would stop at 5 without the minimum
    ar, jac = ar_and_jacobi(
        m, kwargs, max_new_tokens=30, horizon=horizon, output_scores=True, output_logits=True, **options
    )
    assert same(ar, jac), case
    free = _free_run(m, kwargs, n=ar.sequences.shape[1] - kwargs["input_ids"].shape[1])
    if case != "forced_eos_token_id":
        assert not torch.equal(free, ar.sequences), f"{case} did not change the output: the test would prove nothing"
    assert len(ar.scores) == len(jac.scores) == len(ar.logits) == len(jac.logits)
    for a, j in zip(ar.scores + ar.logits, jac.scores + jac.logits):
        torch.testing.assert_close(a, j, rtol=1e-4, atol=1e-4)


def test_bad_words_ids():
    m = model("llama")
    kwargs = inputs(m, seed=12)
    prompt = kwargs["input_ids"].shape[1]
    free = _free_run(m, kwargs)[0, prompt:]
    bad = [[int(free[3])], [int(free[6]), int(free[7])]]
    ar, jac = ar_and_jacobi(m, kwargs, max_new_tokens=30, horizon=30, bad_words_ids=bad)
    assert same(ar, jac)
    assert int(bad[0][0]) not in ar.sequences[0, prompt:].tolist()


def test_list_of_eos_token_ids():
    m = model("gpt2")
    kwargs = inputs(m, seed=13)
    prompt = kwargs["input_ids"].shape[1]
    free = _free_run(m, kwargs)[0, prompt:]
    eos = [int(free[15]), int(free[9])]
    ar, jac = ar_and_jacobi(m, kwargs, max_new_tokens=30, horizon=30, eos_token_id=eos)
    assert same(ar, jac)
    assert ar.sequences.shape[1] < prompt + 30


def test_stop_strings_with_a_tokenizer():
    m = model("llama")
    kwargs = inputs(m, seed=14)
    tok = _tokenizer(m.config.vocab_size)
    prompt = kwargs["input_ids"].shape[1]
    free = _free_run(m, kwargs)[0, prompt:]
    stop = tok.convert_ids_to_tokens(int(free[12]))
    ar, jac = ar_and_jacobi(m, kwargs, max_new_tokens=30, horizon=30, stop_strings=[stop], tokenizer=tok)
    assert same(ar, jac)
    assert ar.sequences.shape[1] < prompt + 30


def test_max_time_returns_a_prefix_of_greedy():
    m = model("llama")
    kwargs = inputs(m, seed=15)
    full = m.generate(**kwargs, max_new_tokens=40, do_sample=False)
    cut = m.generate(**kwargs, max_new_tokens=40, do_sample=False, decoding="jacobi", horizon=8, max_time=1e-6)
    assert cut.shape[1] < full.shape[1]
    assert torch.equal(full[:, : cut.shape[1]], cut)


def test_scores_and_logits_equal_greedy():
    m = model("qwen2")
    kwargs = inputs(m, seed=16, batch_size=2, padding=True)
    ar, jac = ar_and_jacobi(m, kwargs, max_new_tokens=25, horizon=25, output_scores=True, output_logits=True)
    assert same(ar, jac)
    assert len(ar.scores) == len(jac.scores) == len(ar.logits) == len(jac.logits) == 25
    for a, j in zip(ar.scores + ar.logits, jac.scores + jac.logits):
        torch.testing.assert_close(a, j, rtol=1e-4, atol=1e-4)
