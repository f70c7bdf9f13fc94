"""Exact sampling: per-position Gumbel noise turns sampling into a greedy problem that Jacobi solves.

The Jacobi sample must equal the sample transformers' own greedy loop draws with the same
per-position noise (``sampling_processors``), on several architectures, temperatures, filters and
horizons; and the samples must follow the model's distribution.
"""

from __future__ import annotations

import pytest
import torch
from helpers import inputs, model
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pdvla_generate.sampling import GumbelNoise, gumbel, sampling_processors


def _tv(counts: torch.Tensor, probs: torch.Tensor, buckets: int | None = None) -> float:
    """Total variation between empirical counts and probabilities, over the ``buckets`` likeliest ids and the rest."""
    freq = counts / counts.sum()
    if buckets is not None:
        top = probs.argsort(descending=True)[:buckets]
        rest = torch.ones_like(probs, dtype=torch.bool)
        rest[top] = False
        freq = torch.cat([freq[top], freq[rest].sum()[None]])
        probs = torch.cat([probs[top], probs[rest].sum()[None]])
    return 0.5 * float((freq - probs).abs().sum())


def test_noise_is_fixed_per_seed_and_position() -> None:
    assert torch.equal(gumbel(3, 5, (2, 7)), gumbel(3, 5, (2, 7)))
    assert not torch.equal(gumbel(3, 5, (2, 7)), gumbel(3, 6, (2, 7)))
    assert not torch.equal(gumbel(3, 5, (2, 7)), gumbel(4, 5, (2, 7)))
    with pytest.raises(ValueError, match="integer seed"):
        GumbelNoise(1.5, 0)  # type: ignore[arg-type]


def test_gumbel_max_draws_from_the_softmax() -> None:
    logits = torch.tensor([2.0, 1.0, 0.0, -1.0, 0.5])
    draws = torch.stack([(logits + gumbel(seed, 0, (5,))).argmax() for seed in range(6000)])
    assert _tv(torch.bincount(draws, minlength=5).double(), logits.double().softmax(-1)) < 0.03


def test_filters_and_temperature_apply_before_the_noise() -> None:
    scores = torch.tensor([[3.0, 2.5, 0.0, -1.0]])
    ids = torch.zeros(1, 4, dtype=torch.long)
    seen = set()
    for seed in range(300):
        processors = sampling_processors(seed, prompt_length=4, temperature=0.7, top_k=2)
        seen.add(int(processors(ids, scores.clone()).argmax()))
    assert seen == {0, 1}  # top-k removed the rest; both survivors get drawn
    with pytest.raises(ValueError, match="temperature must be > 0"):
        sampling_processors(0, 4, temperature=0.0)
    with pytest.raises(ValueError, match="shorter than its prompt"):
        GumbelNoise(0, prompt_length=9)(ids, scores)


def _ar_sample(m, prompt, seed, max_new_tokens, **warp):
    processors = sampling_processors(seed, prompt["input_ids"].shape[1], **warp)
    return m.generate(**prompt, max_new_tokens=max_new_tokens, do_sample=False, logits_processor=processors)


def _jacobi_sample(m, prompt, seed, max_new_tokens, horizon, **warp):
    return m.generate(
        **prompt, max_new_tokens=max_new_tokens, do_sample=True, decoding="jacobi", horizon=horizon, seed=seed, **warp
    )


@pytest.mark.parametrize("arch", ["llama", "gpt2", "qwen2"])
@pytest.mark.parametrize("horizon", [4, 16])
def test_jacobi_sample_equals_the_ar_sample_with_the_same_noise(arch: str, horizon: int) -> None:
    m = model(arch, sharpness=2.0)  # soft enough that the noise changes the tokens
    for seed in range(3):
        prompt = inputs(m, seed=seed)
        warp = {"temperature": 0.8, "top_k": 20, "top_p": 0.95}
        ar = _ar_sample(m, prompt, seed, 24, **warp)
        greedy = m.generate(**prompt, max_new_tokens=24, do_sample=False)
        assert not torch.equal(ar, greedy)  # it really samples
        assert torch.equal(_jacobi_sample(m, prompt, seed, 24, horizon, **warp), ar)
        # negative control: another seed's noise gives another sample, so the equality can fail
        assert not torch.equal(_jacobi_sample(m, prompt, seed + 100, 24, horizon, **warp), ar)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 10_000),
    temperature=st.sampled_from([0.5, 1.0, 1.7]),
    top_k=st.sampled_from([None, 5, 50]),
    top_p=st.sampled_from([None, 0.8]),
    horizon=st.integers(1, 20),
)
def test_jacobi_sampling_property(seed: int, temperature: float, top_k, top_p, horizon: int) -> None:
    m = model("llama", sharpness=2.0)
    prompt = inputs(m, seed=seed % 7)
    warp = {"temperature": temperature, "top_k": top_k, "top_p": top_p}
    assert torch.equal(_jacobi_sample(m, prompt, seed, 16, horizon, **warp), _ar_sample(m, prompt, seed, 16, **warp))


def test_jacobi_samples_follow_the_model_distribution() -> None:
    """First and second generated tokens over many seeds match the model's exact marginals."""
    m = model("llama", sharpness=3.0)
    prompt = inputs(m, seed=0)
    length = prompt["input_ids"].shape[1]
    free = {"top_k": 0, "eos_token_id": [], "pad_token_id": 0}  # no filtering, no early stop
    samples = torch.stack([_jacobi_sample(m, prompt, s, 2, 2, **free)[0, length:] for s in range(2000)])
    with torch.no_grad():
        first = m(input_ids=prompt["input_ids"]).logits[0, -1].double().softmax(-1)
        vocab = first.shape[0]
        every_first = torch.cat([prompt["input_ids"].expand(vocab, -1), torch.arange(vocab)[:, None]], dim=1)
        second_given_first = m(input_ids=every_first).logits[:, -1].double().softmax(-1)
    second = first @ second_given_first
    assert _tv(torch.bincount(samples[:, 0], minlength=vocab).double(), first, buckets=8) < 0.05
    assert _tv(torch.bincount(samples[:, 1], minlength=vocab).double(), second, buckets=8) < 0.05
    biased = torch.bincount(samples[:, 1], minlength=vocab).double()
    biased[second.argmax()] += 400  # negative control: a visibly wrong sampler fails the same check
    assert _tv(biased, second, buckets=8) > 0.05
