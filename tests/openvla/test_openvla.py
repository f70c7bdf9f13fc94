"""OpenVLA drop-in: ``vla.predict_action(..., decoding="jacobi")`` equals greedy, on a model of OpenVLA's shape.

Runs on transformers 4.40.1 (OpenVLA's pin, no custom_generate) and on the releases the core supports.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
import torch
import transformers
from tiny_openvla import EMPTY_TOKEN, build, cache_length, prompt

import pdvla_generate as pg
from pdvla_generate import openvla
from pdvla_generate.compat import supports_custom_generate

SEEDS = range(5)
GREEDY = {"do_sample": False}


@cache
def vla():
    return pg.enable(build())


def with_empty_token(inputs: dict) -> torch.LongTensor:
    return torch.cat([inputs["input_ids"], torch.tensor([[EMPTY_TOKEN]])], dim=1)


def greedy_ids(m, inputs: dict, n: int, **kwargs) -> torch.LongTensor:
    return m.generate(
        with_empty_token(inputs), pixel_values=inputs["pixel_values"], max_new_tokens=n, **GREEDY, **kwargs
    )


def jacobi_ids(m, inputs: dict, n: int, **kwargs) -> torch.LongTensor:
    return greedy_ids(m, inputs, n, decoding="jacobi", **kwargs)


def mismatches(n: int = 24, horizon: int = 24) -> int:
    m = vla()
    return sum(
        not torch.equal(greedy_ids(m, prompt(s), n), jacobi_ids(m, prompt(s), n, horizon=horizon)) for s in SEEDS
    )


@pytest.mark.parametrize("horizon", [1, 2, 3, 7, None])
@pytest.mark.parametrize("seed", SEEDS)
def test_predict_action_equals_greedy(seed, horizon):
    m, inputs = vla(), prompt(seed)
    kwargs = {"unnorm_key": "bridge", "pixel_values": inputs["pixel_values"], **GREEDY}
    greedy = m.predict_action(inputs["input_ids"], **kwargs)
    jacobi = m.predict_action(inputs["input_ids"], **kwargs, decoding="jacobi", horizon=horizon)
    assert greedy.shape == (7,) and np.array_equal(greedy, jacobi)
    stats = pg.last_stats(m)
    assert stats.new_tokens == 7 and stats.horizon == (horizon or 7)
    assert stats.forward_passes <= 6  # AR needs 6 passes after the prefill


@pytest.mark.parametrize("horizon", [1, 5, 8, 24, 40])
def test_generate_equals_greedy_on_longer_outputs(horizon):
    m = vla()
    for seed in SEEDS:
        greedy = greedy_ids(m, prompt(seed), 24)
        out = jacobi_ids(m, prompt(seed), 24, horizon=horizon, return_dict_in_generate=True)
        assert torch.equal(greedy, out.sequences)
        assert out.jacobi.new_tokens == 24 and out.jacobi.forward_passes <= 23


def test_other_action_dims_and_prompt_already_ending_in_the_empty_token():
    m, inputs = vla(), prompt(7)
    ids = with_empty_token(inputs)
    kwargs = {"unnorm_key": "short", "pixel_values": inputs["pixel_values"], **GREEDY}
    greedy = m.predict_action(ids, **kwargs)
    assert greedy.shape == (3,) and np.array_equal(greedy, m.predict_action(ids, **kwargs, decoding="jacobi"))


def test_the_image_matters():
    m, inputs = vla(), prompt(0)
    other = {**inputs, "pixel_values": torch.randn(1, 3, 12, 12, generator=torch.Generator().manual_seed(5))}
    assert not torch.equal(greedy_ids(m, inputs, 7), greedy_ids(m, other, 7))
    assert torch.equal(greedy_ids(m, other, 7), jacobi_ids(m, other, 7))


def test_warm_start_with_the_answer_converges_in_one_pass():
    """Faster when the model converges early: a correct guess is verified in a single pass (AR: 6)."""
    m, inputs = vla(), prompt(3)
    answer = greedy_ids(m, inputs, 7)[:, -7:]
    kwargs = {"unnorm_key": "bridge", "pixel_values": inputs["pixel_values"], **GREEDY}
    actions = m.predict_action(inputs["input_ids"], **kwargs, decoding="jacobi", init=answer)
    assert np.array_equal(actions, m.predict_action(inputs["input_ids"], **kwargs))
    assert pg.last_stats(m).forward_passes == 1 and pg.last_stats(m).accepted_per_iteration == [6]


def test_processor_mask_one_short_is_completed():
    """predict_action appends 29871 without extending the mask; the decoder counts that token in."""
    m, inputs = vla(), prompt(2)
    short = torch.ones_like(inputs["input_ids"])
    kwargs = {"unnorm_key": "bridge", "pixel_values": inputs["pixel_values"], **GREEDY}
    jacobi = m.predict_action(inputs["input_ids"], attention_mask=short, **kwargs, decoding="jacobi", horizon=7)
    full = torch.ones(1, short.shape[1] + 1, dtype=torch.long)
    assert np.array_equal(jacobi, m.predict_action(with_empty_token(inputs), attention_mask=full, **kwargs))
    assert np.array_equal(jacobi, m.predict_action(inputs["input_ids"], **kwargs))
    if transformers.__version__ == "4.40.1":  # OpenVLA's pin reads the short mask as all ones too
        assert np.array_equal(jacobi, m.predict_action(inputs["input_ids"], attention_mask=short, **kwargs))


def test_logits_processors_apply_like_greedy():
    m = vla()
    for seed in SEEDS:
        greedy = greedy_ids(m, prompt(seed), 16, repetition_penalty=1.5)
        assert torch.equal(greedy, jacobi_ids(m, prompt(seed), 16, horizon=8, repetition_penalty=1.5))


def test_eos_inside_a_block_stops_like_greedy():
    m, inputs = vla(), prompt(6)
    stop = int(greedy_ids(m, inputs, 12)[0, -8])  # the 5th generated token
    greedy = greedy_ids(m, inputs, 12, eos_token_id=stop)
    assert greedy.shape[1] < with_empty_token(inputs).shape[1] + 12 and int(greedy[0, -1]) == stop
    assert torch.equal(greedy, jacobi_ids(m, inputs, 12, horizon=12, eos_token_id=stop))


@pytest.mark.parametrize("horizon", [5, 24])
def test_several_tokens_per_pass_with_processors_eos_and_scores(horizon):
    """Guesses near the answer (``helpers.NearAnswer``): passes of several tokens, each with AR's scores and logits."""
    from helpers import NearAnswer, expected_commits

    m, inputs = vla(), prompt(8)
    free = greedy_ids(m, inputs, 24)[0, -24:]
    options = {"bad_words_ids": [[int(free[5]), int(free[6])]]}  # bans token 6 after token 5: inside a pass
    options["eos_token_id"] = int(greedy_ids(m, inputs, 24, **options)[0, -24:][15])
    options.update(return_dict_in_generate=True, output_scores=True, output_logits=True)
    ar = greedy_ids(m, inputs, 24, **options)
    prompt_length = with_empty_token(inputs).shape[1]
    tokens = ar.sequences[0, prompt_length:]
    assert int(tokens[6]) != int(free[6]) and int(tokens[-1]) == options["eos_token_id"] and len(tokens) < 24
    wrong = [(3, 9, 10)]
    oracle = NearAnswer(tokens[None], prompt_length, wrong, m.language_model.config.vocab_size)
    jac = jacobi_ids(m, inputs, 24, horizon=horizon, init=oracle.init, refine=oracle.refine, **options)
    assert torch.equal(jac.sequences, ar.sequences)
    expected = expected_commits(wrong, 24, horizon, [len(tokens) - 1])
    assert max(expected) > 1 and jac.jacobi.accepted_per_iteration == expected
    for a, j in zip(ar.scores + ar.logits, jac.scores + jac.logits, strict=True):
        torch.testing.assert_close(j, a, rtol=1e-4, atol=1e-4)


def test_cache_left_behind_equals_greedy_cache():
    """No stale entry survives the roll-backs: the final cache is the one AR leaves."""
    m, inputs = vla(), prompt(1)
    ar = greedy_ids(m, inputs, 12, return_dict_in_generate=True)
    jac = jacobi_ids(m, inputs, 12, horizon=12, return_dict_in_generate=True)
    ar_cache, jac_cache = ar.past_key_values, jac.past_key_values
    assert cache_length(jac_cache) == cache_length(ar_cache) == m.n_patches + inputs["input_ids"].shape[1] + 1 + 11
    for (ak, av), (jk, jv) in zip(_layers(ar_cache), _layers(jac_cache)):
        torch.testing.assert_close(jk, ak, atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(jv, av, atol=1e-4, rtol=1e-4)


def _layers(cache_) -> list:
    if isinstance(cache_, tuple):
        return list(cache_)
    if hasattr(cache_, "layers"):
        return [(layer.keys, layer.values) for layer in cache_.layers]
    return list(zip(cache_.key_cache, cache_.value_cache))


def test_negative_control_positions_counted_from_input_ids(monkeypatch):
    """Continuing positions from len(input_ids) instead of the cache length (which holds the patches) is caught."""

    def from_input_ids(sequence, r, past):
        return torch.arange(sequence.shape[1] - r, sequence.shape[1]).unsqueeze(0)

    monkeypatch.setattr(openvla, "window_positions", from_input_ids)
    assert mismatches() == len(SEEDS)


def test_negative_control_cache_not_rolled_back(monkeypatch):
    monkeypatch.setattr(openvla, "rollback", lambda cache_, current, keep: cache_)
    assert mismatches() == len(SEEDS)


def test_negative_controls_pass_without_the_bug():
    assert mismatches() == 0


def test_not_enabled_the_decoding_keyword_is_refused():
    """Without enable the stock generate rejects decoding=: so the equal results above went through the plugin."""
    m, inputs = build(), prompt(0)
    with pytest.raises(ValueError, match="model_kwargs.*not used.*decoding"):
        m.predict_action(
            inputs["input_ids"], unnorm_key="bridge", pixel_values=inputs["pixel_values"], decoding="jacobi"
        )
    pg.enable(m)
    pg.disable(m)
    with pytest.raises(ValueError, match="decoding"):
        m.predict_action(
            inputs["input_ids"], unnorm_key="bridge", pixel_values=inputs["pixel_values"], decoding="jacobi"
        )


def test_the_model_refuses_multi_token_cached_input():
    """The property that makes the adapter necessary: a window cannot go through the model's own forward."""
    m, inputs = vla(), prompt(0)
    out = m(input_ids=with_empty_token(inputs), pixel_values=inputs["pixel_values"], use_cache=True)
    with pytest.raises(AssertionError, match="one new token"):
        m(input_ids=torch.tensor([[31900, 31901]]), past_key_values=out.past_key_values, use_cache=True)


def test_detection_and_explicit_choice():
    m = build()
    assert openvla.is_openvla_like(m) and openvla.select_block_forward(m, None) == "language_model"
    assert openvla.select_block_forward(m, "language_model") == "language_model"
    with pytest.raises(ValueError, match="unknown block_forward"):
        pg.enable(m, block_forward="vision")
    lm = m.language_model
    assert not openvla.is_openvla_like(lm)
    with pytest.raises(ValueError, match="no `language_model`|has none"):
        pg.enable(lm, block_forward="language_model")
    inputs = prompt(4)
    pg.enable(m, block_forward="language_model")
    assert torch.equal(greedy_ids(m, inputs, 7), jacobi_ids(m, inputs, 7))


@pytest.mark.skipif(supports_custom_generate(), reason="this release has custom_generate: the core path works")
def test_plain_models_on_a_release_without_custom_generate_get_a_clear_error():
    with pytest.raises(ValueError, match="custom_generate.*4.57"):
        pg.enable(build().language_model)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"horizon": 0}, "horizon must be >= 1"),
        ({"horizon": 2.5}, "positive integer"),
        ({"num_beams": 2}, "beam search"),
        ({"use_cache": False}, "needs a KV cache"),
        ({"init": "bogus"}, "unknown init"),
        ({"init_token_ids": [40000]}, "outside the vocabulary"),
        ({"inputs_embeds": torch.zeros(1, 3, 32)}, "inputs_embeds is not supported"),
    ],
)
def test_bad_input_gives_a_clear_error(kwargs, message):
    m, inputs = vla(), prompt(0)
    options = {"unnorm_key": "bridge", "pixel_values": inputs["pixel_values"], "do_sample": False, **kwargs}
    with pytest.raises(ValueError, match=message):
        m.predict_action(inputs["input_ids"], **options, decoding="jacobi")


def test_batches_and_padding_are_refused_clearly():
    m, inputs = vla(), prompt(0)
    two = with_empty_token(inputs).expand(2, -1)
    with pytest.raises(ValueError, match="batch size 2.*one prompt at a time"):
        m.generate(two, pixel_values=inputs["pixel_values"].expand(2, -1, -1, -1), max_new_tokens=7, decoding="jacobi")
    padded = torch.ones(1, two.shape[1], dtype=torch.long)
    padded[0, 0] = 0
    with pytest.raises(ValueError, match="padding"):
        jacobi_ids(m, inputs, 7, attention_mask=padded)
    with pytest.raises(ValueError, match="attention_mask has shape"):
        jacobi_ids(m, inputs, 7, attention_mask=torch.ones(1, 3, dtype=torch.long))


@pytest.mark.parametrize("horizon", [3, None])
def test_sampling_equals_the_ar_sample_with_the_same_noise(horizon):
    """do_sample=True: Jacobi draws the sample greedy AR draws over the same per-position noise."""
    m, differs, other_seed = vla(), 0, 0
    for seed in SEEDS:
        inputs = prompt(seed)
        ids, pixels = with_empty_token(inputs), inputs["pixel_values"]
        noise = pg.sampling_processors(seed, ids.shape[1], temperature=1.5, top_k=50)
        ar = m.generate(ids, pixel_values=pixels, max_new_tokens=7, do_sample=False, logits_processor=noise)
        warp = {"max_new_tokens": 7, "do_sample": True, "temperature": 1.5, "top_k": 50, "decoding": "jacobi"}
        sample = m.generate(ids, pixel_values=pixels, horizon=horizon, seed=seed, **warp)
        assert torch.equal(sample, ar)
        differs += not torch.equal(sample, greedy_ids(m, inputs, 7))
        other_seed += not torch.equal(sample, m.generate(ids, pixel_values=pixels, seed=seed + 1, **warp))
    assert differs and other_seed  # it really samples, and the noise decides the sample


def test_compile_is_refused_with_the_reason():
    """The compiled path needs the model's own forward in generate; OpenVLA's route says so instead of ignoring it."""
    m, inputs = vla(), prompt(0)
    with pytest.raises(ValueError, match="drop compile"):
        jacobi_ids(m, inputs, 7, horizon=7, compile=True)
