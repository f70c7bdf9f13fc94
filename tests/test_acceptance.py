"""Approximate acceptance (opt-in): each committed token is checked against the model's own argmax given the tokens
committed before it, recomputed by one uncached forward over the result (teacher forcing).

The test models emit only "action" tokens (a processor suppresses the rest), 64 ids whose bins are their order, and
decode from a warm start a few bins off greedy's answer, so that close guesses are common."""

from __future__ import annotations

import pytest
import torch
from helpers import inputs, model
from transformers import LogitsProcessorList, SuppressTokensLogitsProcessor

import pdvla_generate as pg
from pdvla_generate.acceptance import bins_by_token
from pdvla_generate.tiny import FIRST_REGULAR_ID

N = 24
ACTION_IDS = torch.arange(FIRST_REGULAR_ID, FIRST_REGULAR_ID + 64)
BINS = bins_by_token(ACTION_IDS, 512)  # the tiny models' vocabulary


def _processors(m) -> LogitsProcessorList:
    vocab = m.config.get_text_config().vocab_size
    others = [i for i in range(vocab) if i not in set(ACTION_IDS.tolist())]
    return LogitsProcessorList([SuppressTokensLogitsProcessor(others, device="cpu")])


def _decode(m, kwargs, **jacobi):
    common = dict(max_new_tokens=N, min_new_tokens=N, do_sample=False, return_dict_in_generate=True)
    return m.generate(**kwargs, **common, logits_processor=_processors(m), **jacobi)


def _near(ar, prompt: int, shift: int = 2) -> torch.LongTensor:
    """Greedy's answer with every other token moved ``shift`` bins (within the action ids)."""
    tokens = ar.sequences[:, prompt:].clone()
    bins = BINS[tokens]
    moved = (bins + shift).clamp(max=len(ACTION_IDS) - 1)
    bins[:, 1::2] = moved[:, 1::2]
    return ACTION_IDS[bins]


def _greedy_given_prefix(m, sequences: torch.LongTensor, mask: torch.Tensor, prompt: int) -> torch.LongTensor:
    """The processed argmax at every generated position given the committed tokens before it (no cache)."""
    with torch.no_grad():
        logits = m(input_ids=sequences, attention_mask=mask, use_cache=False).logits.float()
    processors = _processors(m)
    return torch.stack(
        [processors(sequences[:, : prompt + i], logits[:, prompt + i - 1]).argmax(-1) for i in range(N)], dim=1
    )


def _bins(tokens: torch.LongTensor) -> torch.LongTensor:
    return BINS[tokens]


@pytest.fixture(params=["llama", "qwen2"])
def setup(request):
    m = model(request.param)
    kwargs = inputs(m, batch_size=2, padding=True)
    ar = _decode(m, kwargs)
    prompt = kwargs["input_ids"].shape[1]
    mask = torch.cat([kwargs["attention_mask"], torch.ones(2, N, dtype=kwargs["attention_mask"].dtype)], dim=1)
    return m, kwargs, ar, prompt, mask


@pytest.mark.parametrize("per_row", [True, False])
def test_tolerance_zero_is_the_exact_decoder_bit_for_bit(setup, per_row):
    m, kwargs, ar, prompt, _ = setup
    guess = _near(ar, prompt)
    exact = _decode(m, kwargs, decoding="jacobi", init=guess, per_row=per_row)
    zero = _decode(m, kwargs, decoding="jacobi", init=guess, per_row=per_row,
                   acceptance=pg.BinTolerance(ACTION_IDS, 0, m.config.vocab_size))  # fmt: skip
    assert torch.equal(zero.sequences, ar.sequences) and torch.equal(exact.sequences, ar.sequences)
    assert zero.jacobi.accepted_per_iteration == exact.jacobi.accepted_per_iteration


@pytest.mark.parametrize("per_row", [True, False])
@pytest.mark.parametrize("tolerance", [1, 3])
def test_every_committed_token_is_within_k_bins_of_the_models_choice(setup, per_row, tolerance):
    """The bound on every token, and that it binds: some tokens leave greedy's (the negative control of the check).
    The first pass sees the same prefix as the exact decoder's and commits at least as much; later passes need not
    (once a token leaves greedy's, a random model's continuation no longer resembles the warm start)."""
    m, kwargs, ar, prompt, mask = setup
    guess = _near(ar, prompt, shift=tolerance)
    rule = pg.BinTolerance(ACTION_IDS, tolerance, m.config.vocab_size)
    relaxed = _decode(m, kwargs, decoding="jacobi", init=guess, per_row=per_row, acceptance=rule)
    exact = _decode(m, kwargs, decoding="jacobi", init=guess, per_row=per_row)
    out = relaxed.sequences[:, prompt:]
    greedy = _greedy_given_prefix(m, relaxed.sequences, mask, prompt)
    gap = (_bins(out) - _bins(greedy)).abs()
    assert int(gap.max()) <= tolerance
    assert bool((gap > 0).any()), "no guess was relaxed: the test would not see a broken bound"
    assert relaxed.jacobi.accepted_per_iteration[0] >= exact.jacobi.accepted_per_iteration[0]


@pytest.mark.parametrize("per_row", [True, False])
def test_early_exit_leaves_fewer_than_its_threshold_tokens_off_greedy_per_block(setup, per_row):
    m, kwargs, ar, prompt, mask = setup
    guess = _near(ar, prompt, shift=1)
    changes = 3
    early = _decode(m, kwargs, decoding="jacobi", init=guess, per_row=per_row, acceptance=pg.EarlyExit(changes))
    exact = _decode(m, kwargs, decoding="jacobi", init=guess, per_row=per_row)
    greedy = _greedy_given_prefix(m, early.sequences, mask, prompt)
    off = (early.sequences[:, prompt:] != greedy).sum(-1)
    assert int(off.max()) <= changes - 1 and early.jacobi.forward_passes <= exact.jacobi.forward_passes
    strict = _decode(m, kwargs, decoding="jacobi", init=guess, per_row=per_row, acceptance=pg.EarlyExit(1))
    assert torch.equal(strict.sequences, ar.sequences)  # fewer than one change: only a converged block exits


def test_bad_rules_are_refused():
    with pytest.raises(ValueError, match="integer >= 0"):
        pg.BinTolerance(ACTION_IDS, -1, 512)
    with pytest.raises(ValueError, match="distinct"):
        pg.BinTolerance([5, 5], 1, 512)
    with pytest.raises(ValueError, match=">= 1"):
        pg.EarlyExit(0)
    m = model("llama")
    with pytest.raises(ValueError, match="do_sample"):
        m.generate(**inputs(m), max_new_tokens=4, do_sample=True, decoding="jacobi", acceptance=pg.EarlyExit(2))
    with pytest.raises(TypeError, match="BinTolerance"):
        m.generate(**inputs(m), max_new_tokens=4, decoding="jacobi", acceptance="relaxed")


def test_the_compiled_path_applies_the_same_rule():
    """The fixed-shape static-cache path (traced by Dynamo's eager backend): tolerance 0 is exact, 2 keeps the bound."""
    m = model("llama")
    kwargs = inputs(m, batch_size=2, padding=True)
    ar = _decode(m, kwargs)
    prompt = kwargs["input_ids"].shape[1]
    mask = torch.cat([kwargs["attention_mask"], torch.ones(2, N, dtype=kwargs["attention_mask"].dtype)], dim=1)
    guess = _near(ar, prompt, shift=2)
    try:
        for tolerance in (0, 2):
            rule = pg.BinTolerance(ACTION_IDS, tolerance, m.config.vocab_size)
            out = _decode(m, kwargs, decoding="jacobi", init=guess, acceptance=rule, compile={"backend": "eager"})
            greedy = _greedy_given_prefix(m, out.sequences, mask, prompt)
            gap = (_bins(out.sequences[:, prompt:]) - _bins(greedy)).abs()
            assert int(gap.max()) <= tolerance and (tolerance > 0) == bool((gap > 0).any())
            assert tolerance > 0 or torch.equal(out.sequences, ar.sequences)
    finally:
        torch._dynamo.reset()
