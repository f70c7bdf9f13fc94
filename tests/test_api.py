"""The public API: enable/disable, the mixin, the Hub-style folder, init strategies, stats and errors."""

from __future__ import annotations

import warnings

import pytest
import torch
import transformers
from helpers import ar_and_jacobi, inputs, model, same
from packaging.version import Version
from transformers import GenerationMixin, LlamaForCausalLM

import pdvla_generate as pg
from pdvla_generate.tiny import build_tiny_model, constant_logits_model


def test_plain_model_rejects_decoding_until_enabled():
    m = build_tiny_model("llama")
    kwargs = inputs(m)
    with pytest.raises(ValueError, match="not used by the model"):
        m.generate(**kwargs, max_new_tokens=5, decoding="jacobi")
    assert pg.enable(m) is m and pg.is_enabled(m)
    out = m.generate(**kwargs, max_new_tokens=5, decoding="jacobi", horizon=5)
    assert out.shape == (1, kwargs["input_ids"].shape[1] + 5)
    assert pg.disable(m) is m and not pg.is_enabled(m)
    with pytest.raises(ValueError, match="not used by the model"):
        m.generate(**kwargs, max_new_tokens=5, decoding="jacobi")


def test_autoregressive_is_the_stock_generate():
    m = model("llama")
    kwargs = inputs(m, seed=3)
    stock = GenerationMixin.generate(m, **kwargs, max_new_tokens=12, do_sample=False)
    assert torch.equal(m.generate(**kwargs, max_new_tokens=12, do_sample=False), stock)
    assert torch.equal(m.generate(**kwargs, max_new_tokens=12, do_sample=False, decoding="autoregressive"), stock)


def test_custom_generate_callable_directly():
    m = build_tiny_model("gpt2")
    kwargs = inputs(m, seed=4)
    ar = m.generate(**kwargs, max_new_tokens=20, do_sample=False)
    out = m.generate(**kwargs, max_new_tokens=20, do_sample=False, custom_generate=pg.jacobi_generate, horizon=20)
    assert torch.equal(ar, out)


def test_hub_style_custom_generate_folder():
    m = build_tiny_model("llama")
    kwargs = inputs(m, seed=5)
    ar = m.generate(**kwargs, max_new_tokens=20, do_sample=False)
    out = m.generate(
        **kwargs,
        max_new_tokens=20,
        do_sample=False,
        custom_generate=pg.custom_generate_path(),
        trust_remote_code=True,
        decoding="jacobi",
        horizon=8,
        return_dict_in_generate=True,
    )
    assert torch.equal(ar, out.sequences)
    assert out.jacobi is not None and out.jacobi.horizon == 8


class MixinLlama(pg.JacobiGenerationMixin, LlamaForCausalLM):
    pass


def test_mixin_on_a_user_model_class():
    base = build_tiny_model("llama")
    m = MixinLlama(base.config).eval()
    m.load_state_dict(base.state_dict())
    m.generation_config = base.generation_config
    kwargs = inputs(m, seed=6)
    ar = m.generate(**kwargs, max_new_tokens=16, do_sample=False)
    assert torch.equal(ar, base.generate(**kwargs, max_new_tokens=16, do_sample=False))
    assert torch.equal(ar, m.generate(**kwargs, max_new_tokens=16, do_sample=False, decoding="jacobi"))


def test_return_types_and_stats():
    m = model("llama")
    kwargs = inputs(m, seed=7)
    plain = m.generate(**kwargs, max_new_tokens=20, do_sample=False, decoding="jacobi", horizon=7)
    assert isinstance(plain, torch.Tensor) and plain.dtype == torch.long
    ar, jac = ar_and_jacobi(m, kwargs, max_new_tokens=20, horizon=7)
    assert isinstance(jac, pg.JacobiDecoderOnlyOutput) and isinstance(jac, type(ar))
    stats = jac.jacobi
    assert stats.forward_passes == sum(stats.iterations) == len(stats.accepted_per_iteration)
    assert sum(stats.accepted_per_iteration) == 20 - 1
    assert stats.iterations and all(1 <= it <= 7 for it in stats.iterations)
    assert stats.blocks == 3  # 19 tokens after the prefill in blocks of 7
    assert 0 <= stats.fixed_tokens <= 19
    assert stats.wall_time_s > 0 and stats.new_tokens == 20


def test_fixed_tokens_counts_tokens_right_before_their_prefix():
    """Constant logits, a warm start right everywhere but its first guess: the 18 guesses after it are fixed."""
    m = pg.enable(constant_logits_model("llama"))
    kwargs = inputs(m, seed=8)
    prompt = kwargs["input_ids"].shape[1]
    ar = m.generate(**kwargs, max_new_tokens=20, do_sample=False)
    warm = ar[:, prompt:].clone()
    warm[:, 1] = (warm[:, 1] + 1) % m.config.vocab_size
    out = m.generate(
        **kwargs, max_new_tokens=20, do_sample=False, decoding="jacobi", init=warm, return_dict_in_generate=True
    )
    assert torch.equal(out.sequences, ar)
    assert out.jacobi.forward_passes == 2
    assert out.jacobi.fixed_tokens == 18  # tokens 2..19 were right while token 1 was wrong


def test_exact_warm_start_commits_in_one_pass_with_no_fixed_tokens():
    m = model("llama")
    kwargs = inputs(m, seed=8)
    prompt = kwargs["input_ids"].shape[1]
    ar = m.generate(**kwargs, max_new_tokens=20, do_sample=False)
    out = m.generate(
        **kwargs,
        max_new_tokens=20,
        do_sample=False,
        decoding="jacobi",
        init=ar[:, prompt:],
        return_dict_in_generate=True,
    )
    assert torch.equal(out.sequences, ar)
    assert out.jacobi.forward_passes == 1 and out.jacobi.accepted_per_iteration == [19]
    assert out.jacobi.fixed_tokens == 0


@pytest.mark.parametrize("init", ["random", "pad", "repeat", "tensor", "callable"])
def test_every_init_gives_the_greedy_output(init):
    m = model("qwen2")
    kwargs = inputs(m, seed=9)
    spec = {
        "tensor": torch.tensor([5, 6, 7]),
        "callable": lambda seq, n: seq[:, -1:].expand(-1, n) * 0 + 11,
    }.get(init, init)
    ar, jac = ar_and_jacobi(m, kwargs, max_new_tokens=25, horizon=12, init=spec)
    assert same(ar, jac)


def _first_window_guesses(m, kwargs: dict, **options) -> tuple[torch.Tensor, torch.Tensor]:
    """The guesses Jacobi feeds in its first pass (the window after the prefill, last committed token dropped)
    and the output; read off the model's own forward inputs with a pre-hook."""
    pg.support.is_causal(m)  # its probe is a forward of its own, once per model: not one of the passes read here
    fed: list[torch.Tensor] = []
    hook = m.register_forward_pre_hook(lambda module, args, kw: fed.append(kw["input_ids"].clone()), with_kwargs=True)
    try:
        out = m.generate(**kwargs, max_new_tokens=30, do_sample=False, decoding="jacobi", horizon=30, **options)
    finally:
        hook.remove()
    return fed[1][:, 1:], out  # fed[0] is the prefill; a block of 29 feeds 28 guesses after the committed token


def test_random_init_is_reproducible_and_uses_init_token_ids():
    m = model("llama")
    kwargs = inputs(m, seed=10)
    ids = range(200, 256)
    runs = [_first_window_guesses(m, kwargs, init="random", init_token_ids=ids, seed=s) for s in (1, 1, 2)]
    (first, out), (again, out_again), (other, out_other) = runs
    assert first.shape == (1, 28) and first.min() >= 200 and first.max() < 256
    assert torch.equal(first, again), "the same seed must draw the same guesses"
    assert not torch.equal(first, other), "another seed must draw other guesses"
    greedy = m.generate(**kwargs, max_new_tokens=30, do_sample=False)
    assert torch.equal(out, greedy) and torch.equal(out_again, greedy) and torch.equal(out_other, greedy)
    generator = torch.Generator().manual_seed(1)
    drawn = [_first_window_guesses(m, kwargs, init="random", init_token_ids=ids, generator=generator)[0] for _ in "ab"]
    assert torch.equal(drawn[0], first) and not torch.equal(drawn[1], first)  # a generator is not reset per call
    guess = pg.make_initial_guess("random", vocab_size=512, pad_token_id=0, init_token_ids=ids, seed=3)
    block = guess(torch.zeros(2, 4, dtype=torch.long), 4, 50)
    assert (
        block.shape == (2, 50) and block.min() >= 200 and block.max() < 256 and len(set(block.flatten().tolist())) > 1
    )


def test_static_cache():
    m = model("llama")
    kwargs = inputs(m, seed=11)
    for horizon in (5, 30):
        ar, jac = ar_and_jacobi(m, kwargs, max_new_tokens=30, horizon=horizon, cache_implementation="static")
        assert same(ar, jac)


def test_sliding_window_cache_longer_than_the_window():
    m = model("mistral")
    assert m.config.sliding_window < 8 + 40
    kwargs = inputs(m, seed=12)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ar, jac = ar_and_jacobi(m, kwargs, max_new_tokens=40, horizon=16)
    assert same(ar, jac)
    warned = any(issubclass(w.category, RuntimeWarning) and "cannot roll back" in str(w.message) for w in caught)
    falls_back = Version(transformers.__version__) < Version("5.27")  # 5.27 caches record the past and roll back
    assert jac.jacobi.fell_back_to_autoregressive is falls_back and warned is falls_back
    if falls_back:  # on 5.27, passes of several tokens: test_multitoken.py::test_sliding_window_longer_than_the_window
        assert set(jac.jacobi.accepted_per_iteration) == {1}


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"horizon": 0}, "horizon must be >= 1"),
        ({"horizon": -3}, "horizon must be >= 1"),
        ({"horizon": 2.5}, "positive integer"),
        ({"horizon": "7"}, "positive integer"),
        ({"horizon": True}, "positive integer"),
        ({"num_beams": 2}, "num_beams"),
        ({"do_sample": True, "seed": 1.5}, "integer seed"),
        ({"prompt_lookup_num_tokens": 3}, "prompt"),
        ({"init": "zeros"}, "unknown init"),
        ({"init": torch.tensor([1, 10_000])}, "outside the vocabulary"),
        ({"init": torch.tensor([0.5])}, "integer dtype"),
        ({"init_token_ids": [3, 999]}, "outside the vocabulary"),
        ({"init": lambda seq, n: torch.zeros(1, n + 1, dtype=torch.long)}, "must return"),
    ],
)
def test_bad_input_is_a_clear_error(options, message):
    m = model("llama")
    with pytest.raises(ValueError, match=message):
        m.generate(**inputs(m), max_new_tokens=8, decoding="jacobi", **options)


def test_bad_routing_is_a_clear_error():
    m = model("llama")
    kwargs = inputs(m)
    with pytest.raises(ValueError, match="unknown decoding"):
        m.generate(**kwargs, max_new_tokens=4, decoding="parallel")
    with pytest.raises(ValueError, match="only apply to decoding='jacobi'"):
        m.generate(**kwargs, max_new_tokens=4, horizon=4)
    with pytest.raises(ValueError, match="assistant_model"):
        m.generate(**kwargs, max_new_tokens=4, decoding="jacobi", assistant_model=model("llama"))
    with pytest.raises(ValueError, match="use_cache"):
        m.generate(**kwargs, max_new_tokens=4, decoding="jacobi", use_cache=False)
