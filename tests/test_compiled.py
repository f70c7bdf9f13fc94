"""The compiled fast path (``compile=``): fixed-shape passes on a static cache, exact and compiled once.

Most cases trace the forward with torch.compile's "eager" backend: Dynamo captures the same graph and
applies the same guards (so a recompile would show), without the C++ build inductor needs. One case
compiles with the default backend (inductor), as users run it.
"""

from __future__ import annotations

import pytest
import torch
import torch._dynamo
import torch._dynamo.utils
import transformers
from helpers import NearAnswer, answer_of, expected_commits, first_index, inputs, model, same
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from packaging.version import Version
from test_multitoken import free_run

import pdvla_generate as pg
from pdvla_generate.fixed_point import Output
from pdvla_generate.static import StaticBlocks, compile_options, pass_widths
from pdvla_generate.tiny import PAD_TOKEN_ID

TRACED = {"backend": "eager"}
COMPILABLE = ("llama", "gpt2", "qwen2", "gemma", "llava", "idefics3", "smolvlm")
WRONG = (4, 11, 12, 20)
TOKENS = {"do_sample": False, "return_dict_in_generate": True}


def jacobi(m, kwargs, n, horizon, **options):
    return m.generate(**kwargs, max_new_tokens=n, **TOKENS, decoding="jacobi", horizon=horizon, **options)


@pytest.fixture(autouse=True)
def fresh_dynamo():
    """Each test traces its own model: Dynamo's cache per code object would otherwise fill across models."""
    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()
    yield
    torch._dynamo.reset()


@pytest.mark.parametrize("arch", COMPILABLE)
@pytest.mark.parametrize("horizon", [6, 30])
def test_compiled_path_equals_greedy_with_left_padding(arch, horizon):
    """Random guesses, a left-padded batch of 2, blocks shorter and as long as the output, row by row and jointly."""
    m = model(arch)
    for seed in (0, 1):
        kwargs = inputs(m, seed=seed, batch_size=2, padding=True)
        ar = m.generate(**kwargs, max_new_tokens=30, **TOKENS)
        for per_row in (True, False):
            jac = jacobi(m, kwargs, 30, horizon, compile=TRACED, per_row=per_row)
            assert same(ar, jac) and jac.jacobi.per_row == per_row, f"{arch} seed {seed} per_row={per_row}"


@pytest.mark.parametrize("arch", ["llama", "llava"])
@pytest.mark.parametrize("horizon", [9, 30])
def test_compiled_multi_token_passes(arch, horizon):
    """Near-answer guesses: passes commit several tokens, in exactly the predicted pattern."""
    m = model(arch)
    kwargs = inputs(m, seed=21)
    ar = m.generate(**kwargs, max_new_tokens=30, **TOKENS)
    prompt = kwargs["input_ids"].shape[1]
    oracle = NearAnswer(answer_of(ar, prompt, 30), prompt, [WRONG], m.config.get_text_config().vocab_size)
    jac = jacobi(m, kwargs, 30, horizon, compile=TRACED, **oracle.options())
    assert same(ar, jac)
    expected = expected_commits([WRONG], 30, horizon)
    assert max(expected) > 1 and jac.jacobi.accepted_per_iteration == expected


def test_compiled_batch_rows_ending_inside_one_pass():
    """Three rows, EOS at different steps of one multi-token pass (one row never): padded as in AR (the joint
    loop; ``test_static_rows`` has the per-row one)."""
    m = model("llama")
    kwargs = inputs(m, seed=27, batch_size=3, prompt_len=9, padding=True)
    free = free_run(m, kwargs, 30)
    eos = next(
        int(free[0, s])
        for s in range(6, 20)
        if first_index(free, int(free[0, s])).count(None) == 1
        and len({e for e in first_index(free, int(free[0, s])) if e is not None}) == 2
    )
    ends = first_index(free, eos)
    ar = m.generate(**kwargs, max_new_tokens=30, **TOKENS, eos_token_id=eos)
    wrong = [(3,), (25,), (3, 26)]
    oracle = NearAnswer(answer_of(ar, 9, 30), 9, wrong, m.config.vocab_size)
    jac = jacobi(m, kwargs, 30, 30, compile=TRACED, per_row=False, eos_token_id=eos, **oracle.options())
    assert same(ar, jac)
    assert jac.jacobi.accepted_per_iteration == expected_commits(wrong, 30, 30, ends)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 10_000),
    batch=st.integers(1, 3),
    prompt_len=st.integers(2, 12),
    max_new=st.integers(1, 40),
    horizon=st.integers(1, 45),
    arch=st.sampled_from(["llama", "gpt2", "llava"]),
)
def test_property_fixed_shape_path_equals_greedy(seed, batch, prompt_len, max_new, horizon, arch):
    """Any batch, left padding, prompt length, output length and horizon: the fixed-shape passes (run without
    compiling, ``compile={"disable": True}``: the shapes, positions and cache rewinding are under test) give AR's
    tokens and logits."""
    m = model(arch)
    kwargs = inputs(m, seed=seed, batch_size=batch, prompt_len=prompt_len, padding=batch > 1)
    want = {"output_logits": True}
    ar = m.generate(**kwargs, max_new_tokens=max_new, **TOKENS, **want)
    jac = jacobi(m, kwargs, max_new, horizon, compile={"disable": True}, seed=seed, **want)
    assert same(ar, jac)
    for a, j in zip(ar.logits, jac.logits, strict=True):  # float32 sums over a window in another order: ~1e-4
        torch.testing.assert_close(j, a, rtol=1e-3, atol=1e-3)


def test_compiled_scores_and_logits_equal_greedy():
    m = model("llama")
    kwargs = inputs(m, seed=5)
    want = {"output_scores": True, "output_logits": True}
    ar = m.generate(**kwargs, max_new_tokens=20, **TOKENS, **want)
    jac = jacobi(m, kwargs, 20, 8, compile=TRACED, **want)
    assert same(ar, jac) and len(jac.scores) == len(ar.scores) == 20
    for a, j in zip(ar.logits, jac.logits):
        torch.testing.assert_close(j, a, rtol=1e-4, atol=1e-4)


def test_no_recompiles_across_passes_blocks_calls_and_prompts():
    """After one warm-up call, other prompts (other lengths that fit the cache), horizons' blocks and batches'
    passes reuse the one graph: Dynamo is told to fail on any recompile."""
    m = model("llama")
    warm = inputs(m, seed=0, batch_size=2, padding=True)
    jacobi(m, warm, 24, 6, compile=TRACED)
    graphs = torch._dynamo.utils.counters["stats"]["unique_graphs"]
    assert graphs >= 1
    with torch._dynamo.config.patch(error_on_recompile=True):
        for seed, length in [(1, 8), (2, 10), (3, 7)]:
            kwargs = inputs(m, seed=seed, batch_size=2, padding=True, prompt_len=length)
            ar = m.generate(**kwargs, max_new_tokens=24, **TOKENS)
            jac = jacobi(m, kwargs, 24, 6, compile=TRACED)
            assert same(ar, jac) and jac.jacobi.forward_passes > 4
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == graphs


def test_recompile_guard_can_fail():
    """Negative control for the test above: another window width is another shape, and the guard says so."""
    m = model("llama")
    kwargs = inputs(m, seed=0, batch_size=2, padding=True)
    jacobi(m, kwargs, 24, 6, compile=TRACED)
    with torch._dynamo.config.patch(error_on_recompile=True), pytest.raises(Exception, match="ecompil"):
        jacobi(m, kwargs, 24, 7, compile=TRACED)


def test_inductor_compiled_path_is_exact_and_compiles_once():
    """The default backend, as users run it: one graph for every pass of three calls."""
    m = model("llava")
    outputs = []
    for seed in range(3):
        kwargs = inputs(m, seed=seed, batch_size=2, padding=True)
        ar = m.generate(**kwargs, max_new_tokens=21, **TOKENS)
        jac = jacobi(m, kwargs, 21, 21, compile=True)
        outputs.append(same(ar, jac))
    assert outputs == [True, True, True]
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == len(pass_widths(21)) == 3  # one per width


def test_stale_cache_entries_change_the_output(monkeypatch):
    """Negative control: a pass that rewinds the write offset to the end of what it fed, not of what it kept,
    leaves the rejected guesses in the cache."""
    from pdvla_generate.static import rollback

    if Version(transformers.__version__) < Version("5"):
        pytest.skip("4.x static caches write at explicit cache positions: there is no write offset to rewind")
    m = model("llama")
    kwargs = inputs(m, seed=3, batch_size=2, padding=True)
    ar = m.generate(**kwargs, max_new_tokens=10, **TOKENS)
    assert same(ar, jacobi(m, kwargs, 10, 6, compile=TRACED, per_row=False))

    def keep_rejected(self, past, fed, kept):
        self.cache = rollback(self.cache, past + self.fed, past + fed)

    monkeypatch.setattr(StaticBlocks, "keep", keep_rejected)
    assert not same(ar, jacobi(m, kwargs, 10, 6, compile=TRACED, per_row=False))


def test_wrong_positions_change_the_output(monkeypatch):
    """Negative control: positions that ignore the left padding are caught by the padded row."""
    m = model("llama")
    kwargs = inputs(m, seed=3, batch_size=2, padding=True)
    ar = m.generate(**kwargs, max_new_tokens=30, **TOKENS)
    init = StaticBlocks.__init__

    def unpadded(self, *args, **kw):
        init(self, *args, **kw)
        self.offsets = {w: torch.arange(w)[None, :].expand_as(o) for w, o in self.offsets.items()}

    monkeypatch.setattr(StaticBlocks, "__init__", unpadded)
    assert not same(ar, jacobi(m, kwargs, 30, 6, compile=TRACED, per_row=False))


@pytest.mark.parametrize(
    ("arch", "message"),
    [("paligemma", "token_type_ids"), ("mistral", "sliding-window")],
)
def test_models_the_compiled_path_cannot_take_are_refused(arch, message):
    m = model(arch)
    with pytest.raises(ValueError, match=message) as err:
        jacobi(m, inputs(m, seed=0), 10, 5, compile=TRACED)
    assert "compile=False" in str(err.value)


def test_non_causal_models_are_refused():
    """The mask spans the whole cache and only causality hides what lies past a query: a BERT-style decoder
    (which the eager path decodes one token per pass) gets a refusal naming the reason."""
    from transformers import BertConfig, BertLMHeadModel

    sizes = {"hidden_size": 32, "num_hidden_layers": 1, "num_attention_heads": 2, "intermediate_size": 64}
    config = BertConfig(vocab_size=100, **sizes)
    m = pg.enable(BertLMHeadModel(config).eval())
    ids = torch.randint(5, 100, (1, 6), generator=torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match="not causal.*compile=False"):
        m.generate(input_ids=ids, max_new_tokens=4, do_sample=False, decoding="jacobi", compile=TRACED)


def test_a_models_failure_on_the_static_path_is_one_clear_error(monkeypatch):
    def fails(self, sequence, r, past):
        raise RuntimeError("shapes cannot be multiplied")

    monkeypatch.setattr(StaticBlocks, "run", fails)
    m = model("llama")
    with pytest.raises(pg.UnsupportedModelError, match="LlamaForCausalLM.*shapes cannot be multiplied.*compile=False"):
        jacobi(m, inputs(m), 8, 4, compile=TRACED)


def test_pass_widths_halve_down_to_four():
    assert pass_widths(21) == (21, 11, 6)
    assert pass_widths(71) == (71, 36, 18, 9, 5)
    assert pass_widths(8) == (8, 4) and pass_widths(3) == (3,) and pass_widths(1) == (1,)


def test_narrow_passes_feed_the_narrowest_width_that_holds_them(monkeypatch):
    """A pass with r open positions feeds min{w >= r}: the late passes of a block are cheap."""
    fed = []
    run = StaticBlocks.run

    def spy(self, sequence, r, past):
        out = run(self, sequence, r, past)
        fed.append((r, self.fed))
        return out

    monkeypatch.setattr(StaticBlocks, "run", spy)
    m = model("llama")
    kwargs = inputs(m, seed=4)
    out = jacobi(m, kwargs, 22, 21, compile=TRACED)
    assert same(m.generate(**kwargs, max_new_tokens=22, **TOKENS), out)
    decoding = fed[-out.jacobi.forward_passes :]  # not the warm-up passes of a first call
    assert decoding and all(w == min(x for x in pass_widths(21) if x >= r) for r, w in decoding)
    assert {w for _, w in decoding} == {21, 11, 6}


def test_compile_option_values():
    assert compile_options(False, torch.device("cpu")) is None
    assert compile_options(True, torch.device("cpu")) == {"dynamic": False}
    assert compile_options(True, torch.device("cuda")) == {"mode": "reduce-overhead", "dynamic": False}
    assert compile_options({"backend": "eager"}, torch.device("cpu")) == {"backend": "eager"}
    with pytest.raises(TypeError, match="compile must be"):
        compile_options("max-autotune", torch.device("cpu"))
    m = model("llama")
    with pytest.raises(ValueError, match="only apply to decoding='jacobi'"):
        m.generate(**inputs(m), max_new_tokens=4, compile=True)


# ------------------------------------------------------------------------------------------------
# one device-to-host copy per pass: the vectorised commit equals the token-by-token one
# ------------------------------------------------------------------------------------------------


def _criteria(eos: int, max_length: int):
    from transformers.generation.stopping_criteria import (
        EosTokenCriteria,
        MaxLengthCriteria,
        StoppingCriteriaList,
    )

    return StoppingCriteriaList([MaxLengthCriteria(max_length), EosTokenCriteria(eos)])


@pytest.mark.parametrize("seed", range(20))
def test_vectorised_commit_equals_token_by_token(seed):
    gen = torch.Generator().manual_seed(seed)
    batch, r, eos = 3, 6, 5
    prompt = torch.randint(3, 9, (batch, 4), generator=gen)
    max_length = 4 + int(torch.randint(3, 12, (1,), generator=gen))
    pad = torch.tensor(PAD_TOKEN_ID)
    slow, fast = outs = [Output(prompt, _criteria(eos, max_length), max_length, pad=pad) for _ in range(2)]
    slow.vectorised = False
    assert fast.vectorised
    done = [False, False]
    while not all(done) and slow.remaining > 0:
        r_now = min(r, slow.remaining)
        new = torch.randint(3, 9, (batch, r_now), generator=gen)
        accept = torch.randint(1, r_now + 1, (batch,), generator=gen)
        results = []
        for k, out in enumerate(outs):
            tokens = out.mask_finished(new)
            a = torch.where(out.unfinished, accept, r_now)
            results.append(out.commit(tokens, a, tokens.float(), tokens.float()))
            done[k] = results[-1][2]
        (n_slow, alive_slow, done_slow), (n_fast, alive_fast, done_fast) = results
        assert (n_slow, done_slow) == (n_fast, done_fast)
        assert torch.equal(alive_slow, alive_fast)
        assert torch.equal(slow.ids, fast.ids) and torch.equal(slow.unfinished, fast.unfinished)


def test_action_grammar_window_equals_per_position():
    """The VLA's action grammar masks a whole window at once exactly as per position."""
    from transformers.generation.logits_process import LogitsProcessorList

    from pdvla_generate.actions import ActionTokenizer
    from pdvla_generate.chunking import ChunkFormat
    from pdvla_generate.fixed_point import process_window
    from pdvla_generate.vla.modeling_vla import ActionGrammar

    tokenizer = ActionTokenizer(300, 256)
    fmt = ChunkFormat(2, 3, 20, 21)
    grammar = ActionGrammar(5, fmt, tokenizer)
    logits = torch.randn(2, 8, 300)
    ids = torch.randint(0, 300, (2, 5 + 2 + 7))
    for base in (5, 6, 7):
        window = process_window(LogitsProcessorList([grammar]), ids, logits, base)
        each = torch.stack([grammar(ids[:, : base + i], logits[:, i].clone()) for i in range(8)], dim=1)
        assert torch.equal(window, each)
