"""Passes that commit several tokens: the paths a random model (one token per pass) never reaches.

From random guesses a sharp random model commits one token per pass, so whatever happens only when a
pass commits several tokens (processors at window positions >= 1, EOS inside a commit, scores of the
later tokens of a pass, batch rows that disagree on how much to commit) would go untested. Here the
guesses are the greedy answer with a few wrong cells (``NearAnswer``): each pass commits through the
next wrong cell, in a pattern ``expected_commits`` predicts, and every test checks that pattern, so
none can fall back to the one-token case unnoticed.
"""

from __future__ import annotations

import itertools
import warnings

import pytest
import torch
import transformers
from helpers import NearAnswer, answer_of, expected_commits, first_index, inputs, model, same
from packaging.version import Version

import pdvla_generate as pg
from pdvla_generate.tiny import ARCHITECTURES, PAD_TOKEN_ID, constant_logits_model

GREEDY = {"do_sample": False, "return_dict_in_generate": True, "output_scores": True, "output_logits": True}
WRONG = (4, 11, 12, 20)  # generated positions guessed wrong: commits of 4, 7, 1, 8, ... tokens
ROLLS_SLIDING_WINDOWS_BACK = Version(transformers.__version__) >= Version("5.27")


def free_run(m, kwargs: dict, n: int) -> torch.LongTensor:
    """Greedy tokens without EOS (every row runs ``n`` tokens), generated part only."""
    out = m.generate(**kwargs, max_new_tokens=n, do_sample=False, eos_token_id=[], pad_token_id=PAD_TOKEN_ID)
    return out[:, kwargs["input_ids"].shape[1] :]


def near_answer_run(m, kwargs: dict, n: int, horizon: int, wrong, **options):
    """AR, then Jacobi guessing AR's answer with ``wrong[row]`` cells wrong; both with scores and logits."""
    prompt = kwargs["input_ids"].shape[1]
    ar = m.generate(**kwargs, max_new_tokens=n, **GREEDY, **options)
    oracle = NearAnswer(answer_of(ar, prompt, n), prompt, wrong, m.config.get_text_config().vocab_size)
    jac = m.generate(
        **kwargs, max_new_tokens=n, **GREEDY, **options, decoding="jacobi", horizon=horizon, **oracle.options()
    )
    return ar, jac


def assert_equal_outputs(ar, jac) -> None:
    """Same tokens, and the same scores and logits at every step (the later tokens of a pass included).

    Finished rows included: after its EOS a row is fed padding, as in AR.
    """
    assert same(ar, jac)
    assert len(ar.scores) == len(jac.scores) == len(jac.logits) == len(ar.logits)
    for step in range(len(ar.scores)):
        for name in ("scores", "logits"):
            a, j = getattr(ar, name)[step], getattr(jac, name)[step]
            # float32 rounding of a window's matmuls grows with the logits' scale (1.4e-4 seen on a 13.5 scale
            # on an AMD EPYC); a wrong position or a stale cache entry moves them by far more
            atol = 1e-4 * max(1.0, float(a.abs().max()) / 5)
            torch.testing.assert_close(j, a, rtol=1e-4, atol=atol, msg=f"{name} of step {step}")


def assert_commits(jac, expected: list[int]) -> None:
    """The pass pattern is the predicted one and really has multi-token passes."""
    assert max(expected) > 1, "the case must commit several tokens in some pass"
    assert jac.jacobi.accepted_per_iteration == expected
    assert jac.jacobi.forward_passes == len(expected)


@pytest.mark.parametrize("arch", ARCHITECTURES)
@pytest.mark.parametrize("horizon", [9, 30])
def test_several_tokens_per_pass_equal_greedy(arch, horizon):
    """Every architecture, blocks shorter and as long as the output: AR's tokens, scores and logits."""
    # before 5.27 a cache longer than Mistral's window falls back to one token per pass (tested below)
    m = model(arch, **({"sliding_window": 128} if arch == "mistral" and not ROLLS_SLIDING_WINDOWS_BACK else {}))
    ar, jac = near_answer_run(m, inputs(m, seed=21), 30, horizon, [WRONG])
    assert_equal_outputs(ar, jac)
    assert_commits(jac, expected_commits([WRONG], 30, horizon, scores=True))


def test_constant_logits_commit_the_whole_block_with_its_scores():
    """A model whose every position predicts one token converges in one or two passes from any guess."""
    m = pg.enable(constant_logits_model("llama"))
    kwargs = inputs(m, seed=22)
    ar = m.generate(**kwargs, max_new_tokens=20, **GREEDY)
    jac = m.generate(**kwargs, max_new_tokens=20, **GREEDY, decoding="jacobi", init="pad")
    assert_equal_outputs(ar, jac)
    assert jac.jacobi.accepted_per_iteration == [1, 18]  # pad guesses are wrong once, then all agree


# ------------------------------------------------------------------------------------------------
# logits processors and stopping criteria inside multi-token passes
# ------------------------------------------------------------------------------------------------


def _processor_options(case: str, free: torch.LongTensor) -> dict:
    """Options built from the free run ``free`` (generated tokens of one row) so that they change it."""
    first, deep = int(free[0]), int(free[9])
    return {
        "suppress_first_and_deep": {"suppress_tokens": [first, deep]},
        "sequence_bias_first": {"sequence_bias": {(first,): -50.0}},
        "min_new_tokens_eos_first": {"min_new_tokens": 8, "eos_token_id": first},
        "repetition_penalty": {"repetition_penalty": 3.0},
        "no_repeat_ngram_size": {"no_repeat_ngram_size": 1},
        "bad_words_pair_in_block": {"bad_words_ids": [[int(free[5]), int(free[6])]]},
    }[case]


# case -> whether it changes the first generated token (every case must change one deep inside a pass)
PROCESSOR_CASES = {
    "suppress_first_and_deep": True,
    "sequence_bias_first": True,
    "min_new_tokens_eos_first": True,
    "repetition_penalty": False,
    "no_repeat_ngram_size": False,
    "bad_words_pair_in_block": False,
}


@pytest.mark.parametrize("case", sorted(PROCESSOR_CASES))
def test_processors_in_multi_token_passes(case):
    """Processors see, at every window position, the prefix AR had; the first token is processed too."""
    m = model("llama")
    kwargs = inputs(m, seed=23)
    prompt = kwargs["input_ids"].shape[1]
    free = free_run(m, kwargs, 30)[0]
    options = _processor_options(case, free)
    ar, jac = near_answer_run(m, kwargs, 30, 30, [WRONG], **options)
    assert_equal_outputs(ar, jac)
    tokens = ar.sequences[0, prompt:]
    changed = (tokens != free[: len(tokens)]).nonzero().flatten().tolist()
    assert changed, f"{case} did not change the output: the test would prove nothing"
    assert (changed[0] == 0) == PROCESSOR_CASES[case], f"{case} first changed token {changed[0]}"
    assert any(1 <= c < 30 and c not in WRONG for c in changed), "a token inside a multi-token commit must change"
    ends = first_index(tokens[None], options["eos_token_id"]) if "eos_token_id" in options else None
    assert_commits(jac, expected_commits([WRONG], 30, 30, ends, scores=True))


def test_processors_with_constant_logits_change_every_token_of_one_pass():
    """no_repeat_ngram_size on a constant model: AR walks down the bias; one pass must reproduce the walk."""
    m = pg.enable(constant_logits_model("llama"))
    kwargs = inputs(m, seed=24)
    prompt = kwargs["input_ids"].shape[1]
    ar = m.generate(**kwargs, max_new_tokens=20, **GREEDY, no_repeat_ngram_size=1)
    assert len(set(ar.sequences[0, prompt:].tolist())) == 20, "every token must differ from all before it"
    ar, jac = near_answer_run(m, kwargs, 20, 20, [()], no_repeat_ngram_size=1)
    assert_equal_outputs(ar, jac)
    assert_commits(jac, [19])


def test_stop_string_spanning_tokens_of_one_pass():
    """A stop string made of two generated tokens, both inside one multi-token commit."""
    from test_processors import _tokenizer

    m = model("llama")
    kwargs = inputs(m, seed=25)
    tok = _tokenizer(m.config.vocab_size)
    free = free_run(m, kwargs, 30)[0]
    stop = "".join(tok.convert_ids_to_tokens([int(free[14]), int(free[15])]))
    options = {"stop_strings": [stop], "tokenizer": tok}
    ar, jac = near_answer_run(m, kwargs, 30, 30, [WRONG], **options)
    assert_equal_outputs(ar, jac)
    end = ar.sequences.shape[1] - kwargs["input_ids"].shape[1] - 1
    assert end < 29, "the stop string must stop generation early"
    assert_commits(jac, expected_commits([WRONG], 30, 30, [end], scores=True))


# ------------------------------------------------------------------------------------------------
# EOS inside a multi-token commit, alone and in batches
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("arch", ["llama", "gpt2", "llava"])
@pytest.mark.parametrize("horizon", [8, 30])
def test_eos_inside_a_multi_token_commit(arch, horizon):
    """Nothing after EOS is emitted, though the pass that reached EOS had agreed on more tokens."""
    m = model(arch)
    kwargs = inputs(m, seed=26)
    eos = int(free_run(m, kwargs, 30)[0, 15])
    ar, jac = near_answer_run(m, kwargs, 30, horizon, [(4,)], eos_token_id=eos)
    assert_equal_outputs(ar, jac)
    end = first_index(ar.sequences[:, kwargs["input_ids"].shape[1] :], eos)[0]
    assert end is not None and end >= 5 and ar.sequences.shape[1] == kwargs["input_ids"].shape[1] + end + 1
    assert_commits(jac, expected_commits([(4,)], 30, horizon, [end], scores=True))


def _batch_with_staggered_eos(arch: str, seed: int = 27):
    """A 3-row left-padded batch and an EOS id that ends the rows at different steps (one row never)."""
    m = model(arch)
    kwargs = inputs(m, seed=seed, batch_size=3, prompt_len=9, padding=True)
    free = free_run(m, kwargs, 30)
    for step in range(6, 20):
        eos = int(free[0, step])
        ends = first_index(free, eos)
        if ends.count(None) == 1 and len({e for e in ends if e is not None}) == 2:
            return m, kwargs, eos, ends
    raise AssertionError("no EOS id ends two rows at different steps: pick another seed")


@pytest.mark.parametrize("arch", ["llama", "qwen2", "paligemma"])
def test_batch_rows_ending_inside_one_pass_are_padded(arch):
    """Rows hit EOS at different steps of one multi-token pass; the others go on; finished rows get padding."""
    m, kwargs, eos, ends = _batch_with_staggered_eos(arch)
    wrong = [(3,), (25,), (3, 26)]
    ar, jac = near_answer_run(m, kwargs, 30, 30, wrong, eos_token_id=eos)
    assert_equal_outputs(ar, jac)
    tokens = ar.sequences[:, kwargs["input_ids"].shape[1] :]
    assert all(bool((tokens[r, e + 1 :] == PAD_TOKEN_ID).all()) for r, e in enumerate(ends) if e is not None)
    assert_commits(jac, expected_commits(wrong, 30, 30, ends, scores=True))


def test_scores_of_finished_rows_equal_greedy():
    """Warm start from a run without EOS (the real continuation): rows end inside one pass. AR feeds a finished
    row padding, so with scores requested the pass stops at each row's EOS and the rest is decoded from
    padding: every step's scores and logits equal AR's, finished rows included."""
    m, kwargs, eos, ends = _batch_with_staggered_eos("llama")
    ar = m.generate(**kwargs, max_new_tokens=30, **GREEDY, eos_token_id=eos)
    jac = m.generate(
        **kwargs, max_new_tokens=30, **GREEDY, eos_token_id=eos, decoding="jacobi", init=free_run(m, kwargs, 30)
    )
    assert same(ar, jac)
    assert_equal_outputs(ar, jac)
    finished = sorted(e for e in ends if e is not None)
    assert jac.jacobi.accepted_per_iteration[0] == finished[0] and max(jac.jacobi.accepted_per_iteration) > 1


def test_tokens_only_output_ends_at_an_eos_inside_a_pass():
    """Tokens only: the whole warm start is right, the pass reaches EOS mid-way and nothing follows it."""
    m = model("llama")
    kwargs = inputs(m, seed=23)
    free = free_run(m, kwargs, 30)
    eos = int(free[0, 12])
    end = first_index(free, eos)[0]
    tokens_only = {"do_sample": False, "return_dict_in_generate": True, "eos_token_id": eos}
    ar = m.generate(**kwargs, max_new_tokens=30, **tokens_only)
    jac = m.generate(**kwargs, max_new_tokens=30, **tokens_only, decoding="jacobi", init=free)
    assert 1 < end < 29 and ar.sequences.shape[1] == kwargs["input_ids"].shape[1] + end + 1
    assert same(ar, jac) and jac.jacobi.accepted_per_iteration == [end]


def test_tokens_only_do_not_stop_at_a_rows_eos():
    """Without scores or logits a finished row's inputs do not matter: the warm start commits in one pass."""
    m, kwargs, eos, ends = _batch_with_staggered_eos("llama")
    tokens_only = {"do_sample": False, "return_dict_in_generate": True, "eos_token_id": eos}
    ar = m.generate(**kwargs, max_new_tokens=30, **tokens_only)
    jac = m.generate(**kwargs, max_new_tokens=30, **tokens_only, decoding="jacobi", init=free_run(m, kwargs, 30))
    assert same(ar, jac) and jac.jacobi.accepted_per_iteration == [29]


def test_finished_rows_no_longer_hold_the_batch_back():
    """Wrong guesses after a row's EOS cost no pass: only unfinished rows decide how much a pass commits."""
    m, kwargs, eos, ends = _batch_with_staggered_eos("llama")
    done = next(r for r, e in enumerate(ends) if e is not None and e + 4 < 28)
    after_eos = tuple(range(ends[done] + 2, 29, 2))
    wrong = [after_eos if r == done else (2,) for r in range(3)]
    ar, jac = near_answer_run(m, kwargs, 30, 30, wrong, eos_token_id=eos)
    assert_equal_outputs(ar, jac)
    blind = [() if r == done else cells for r, cells in enumerate(wrong)]
    assert_commits(
        jac, expected_commits(blind, 30, 30, ends, scores=True)
    )  # as if the finished row had guessed nothing


def test_rows_that_converge_at_different_passes():
    """One row is given its answer, the others random guesses: the batch commits only what every row agrees on."""
    m = model("qwen2")
    kwargs = inputs(m, seed=28, batch_size=3, prompt_len=7, padding=True)
    prompt = kwargs["input_ids"].shape[1]
    ar = m.generate(**kwargs, max_new_tokens=24, **GREEDY)
    answer = answer_of(ar, prompt, 24)
    guesses = torch.randint(3, 500, answer.shape, generator=torch.Generator().manual_seed(0))
    guesses[1] = answer[1]
    jac = m.generate(**kwargs, max_new_tokens=24, **GREEDY, decoding="jacobi", init=guesses)
    assert_equal_outputs(ar, jac)
    assert jac.jacobi.accepted_per_iteration[0] == 1, "the rows with random guesses limit the first pass"
    alone = m.generate(
        **{k: v[1:2] for k, v in kwargs.items()}, max_new_tokens=24, **GREEDY, decoding="jacobi", init=answer[1:2]
    )
    assert alone.jacobi.accepted_per_iteration == [23], "alone, the row with its answer converges in one pass"
    wrong = [(5,), (9, 17), (13,)]
    ar, jac = near_answer_run(m, kwargs, 24, 24, wrong)
    assert_equal_outputs(ar, jac)
    assert_commits(jac, expected_commits(wrong, 24, 24, scores=True))


# ------------------------------------------------------------------------------------------------
# caches: sliding windows and static caches
# ------------------------------------------------------------------------------------------------


def test_sliding_window_longer_than_the_window():
    """5.27 caches record the past and roll back (several tokens per pass, no warning); older ones fall back."""
    m = model("mistral")
    assert m.config.sliding_window < 8 + 40
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ar, jac = near_answer_run(m, inputs(m, seed=29), 40, 16, [WRONG])
    assert_equal_outputs(ar, jac)
    warned = [w for w in caught if issubclass(w.category, RuntimeWarning) and "cannot roll back" in str(w.message)]
    assert jac.jacobi.fell_back_to_autoregressive is not ROLLS_SLIDING_WINDOWS_BACK
    assert bool(warned) is not ROLLS_SLIDING_WINDOWS_BACK
    if ROLLS_SLIDING_WINDOWS_BACK:
        assert_commits(jac, expected_commits([WRONG], 40, 16, scores=True))
    else:
        assert set(jac.jacobi.accepted_per_iteration) == {1}


def _cache_of(out):
    return out.past_key_values if getattr(out, "past_key_values", None) is not None else out.cache


def _snapshot(cache) -> tuple[int, list[tuple[torch.Tensor, torch.Tensor]]]:
    """Length and layer contents; generate hands the same static cache object to the next call, which resets it."""
    return int(cache.get_seq_length()), [(layer.keys.clone(), layer.values.clone()) for layer in cache.layers]


def test_static_cache_left_as_autoregressive_decoding_leaves_it():
    """After an early EOS the window's rejected tail must not linger: same length and entries as AR's cache."""
    m = model("llama")
    kwargs = inputs(m, seed=26)
    eos = int(free_run(m, kwargs, 30)[0, 15])
    options = {"eos_token_id": eos, "cache_implementation": "static", "max_new_tokens": 30, **GREEDY}
    ar = m.generate(**kwargs, **options)
    ar_length, ar_layers = _snapshot(_cache_of(ar))
    prompt = kwargs["input_ids"].shape[1]
    oracle = NearAnswer(answer_of(ar, prompt, 30), prompt, [(4,)], m.config.vocab_size)
    jac = m.generate(**kwargs, **options, decoding="jacobi", **oracle.options())
    assert_equal_outputs(ar, jac)
    end = first_index(ar.sequences[:, prompt:], eos)[0]
    assert_commits(jac, expected_commits([(4,)], 30, 30, [end], scores=True))
    cache = _cache_of(jac)
    length = ar.sequences.shape[1] - 1
    assert int(cache.get_seq_length()) == ar_length == length
    for (keys, values), layer in zip(ar_layers, cache.layers, strict=True):
        torch.testing.assert_close(layer.keys[..., :length, :], keys[..., :length, :], rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(layer.values[..., :length, :], values[..., :length, :], rtol=1e-4, atol=1e-5)
        if not hasattr(layer, "crop"):  # 4.57, 5.5: roll-back zeroes the rejected slots (4.57 counts non-zero ones)
            assert not layer.keys[..., length:, :].any() and not layer.values[..., length:, :].any()
            assert not keys[..., length:, :].any(), "AR leaves the slots past its length empty"


# ------------------------------------------------------------------------------------------------
# batches whose passes commit several tokens: stop strings, several EOS ids, finished rows, fixed tokens
# (each one caught a planted bug that the single-row and random-guess tests let through: see
# scripts/mutation_check.py)
# ------------------------------------------------------------------------------------------------


def _ends(ar, prompt: int, n: int) -> list[int | None]:
    """Per row, the generated index of its last real token (None: it ran to the ``n``-th token)."""
    ends = []
    for row in ar.sequences[:, prompt:]:
        last = int((row != PAD_TOKEN_ID).nonzero().view(-1)[-1])
        ends.append(None if last == n - 1 else last)
    return ends


def test_stop_strings_end_a_tokens_only_batch_inside_multi_token_passes():
    """Tokens only (the token-by-token commit, since a stop string is no EOS id), three rows, each stopped by a
    stop string of its own inside a pass that agreed on more: nothing after the last row's stop is emitted."""
    from test_processors import _tokenizer

    m = model("llama")
    kwargs = inputs(m, seed=25, batch_size=3, prompt_len=9, padding=True)
    prompt = kwargs["input_ids"].shape[1]
    tok = _tokenizer(m.config.vocab_size)
    free = free_run(m, kwargs, 30)
    options = {"tokenizer": tok, "do_sample": False, "return_dict_in_generate": True}
    for at in itertools.product((8, 5, 11, 3), (14, 9, 17, 6), (11, 20, 7, 15)):
        stops = ["".join(tok.convert_ids_to_tokens([int(free[r, a]), int(free[r, a + 1])])) for r, a in enumerate(at)]
        ar = m.generate(**kwargs, max_new_tokens=30, **options, stop_strings=stops)
        ends = _ends(ar, prompt, 30)
        if None not in ends and len(set(ends)) == 3 and max(ends) < 28:
            break
    assert None not in ends and len(set(ends)) == 3 and max(ends) < 28, "every row must stop early, apart"
    options["stop_strings"] = stops
    wrong = [(3, 20), (5, 17), (2, 9)]
    oracle = NearAnswer(answer_of(ar, prompt, 30), prompt, wrong, m.config.vocab_size)
    jac = m.generate(**kwargs, max_new_tokens=30, **options, decoding="jacobi", **oracle.options())
    assert same(ar, jac) and not jac.jacobi.per_row
    assert_commits(jac, expected_commits(wrong, 30, 30, ends))


def _two_eos_ids(m, kwargs):
    """Two EOS ids that end rows 0 and 1 at different steps and row 2 never, and an id that never occurs."""
    free = free_run(m, kwargs, 30)
    for a, b in ((x, y) for x in range(4, 12) for y in range(12, 24)):
        ids = [int(free[0, a]), int(free[1, b])]
        ends = [min((e for e in (first_index(free[r : r + 1], i)[0] for i in ids) if e is not None), default=None)
                for r in range(3)]  # fmt: skip
        if ends[0] == a and ends[1] == b and ends[2] is None:
            unused = next(t for t in range(3, m.config.vocab_size) if not bool((free == t).any()))
            return [unused, *ids], ends
    raise AssertionError("no pair of EOS ids ends the rows apart: pick another seed")


@pytest.mark.parametrize("per_row", [True, False])
def test_several_eos_ids_end_rows_inside_multi_token_passes(per_row):
    """eos_token_id as a list whose first id never occurs: rows end at the second and third, inside passes that
    commit several tokens, jointly and row by row (the vectorised commit must look at every id)."""
    m = model("llama")
    kwargs = inputs(m, seed=27, batch_size=3, prompt_len=9, padding=True)
    eos, ends = _two_eos_ids(m, kwargs)
    wrong = [(3,), (6, 20), (4, 13)]
    tokens_only = {"do_sample": False, "return_dict_in_generate": True, "eos_token_id": eos}
    ar = m.generate(**kwargs, max_new_tokens=30, **tokens_only)
    prompt = kwargs["input_ids"].shape[1]
    oracle = NearAnswer(answer_of(ar, prompt, 30), prompt, wrong, m.config.vocab_size)
    jac = m.generate(**kwargs, max_new_tokens=30, **tokens_only, decoding="jacobi", per_row=per_row,
                     **oracle.options())  # fmt: skip
    assert same(ar, jac) and jac.jacobi.per_row == per_row
    tokens = jac.sequences[:, prompt:]
    assert all(bool((tokens[r, e + 1 :] == PAD_TOKEN_ID).all()) for r, e in enumerate(ends) if e is not None)
    if not per_row:
        assert_commits(jac, expected_commits(wrong, 30, 30, ends))


@pytest.mark.parametrize("scores", [False, True])
def test_finished_rows_do_not_hold_back_the_later_blocks_of_a_joint_batch(scores):
    """Blocks of 8: a row that ended in the first block guesses real tokens (not padding) in every later block;
    the joint batch must still commit what the unfinished rows agree on, as if that row guessed nothing."""
    m, kwargs, eos, ends = _batch_with_staggered_eos("llama")
    done = min((r for r, e in enumerate(ends) if e is not None), key=lambda r: ends[r])
    assert ends[done] < 7, "the row must end inside the first block"
    wrong = [tuple(range(ends[done] + 2, 30)) if r == done else (3, 19) for r in range(3)]
    options = GREEDY if scores else {"do_sample": False, "return_dict_in_generate": True}
    prompt = kwargs["input_ids"].shape[1]
    ar = m.generate(**kwargs, max_new_tokens=30, **options, eos_token_id=eos)
    oracle = NearAnswer(answer_of(ar, prompt, 30), prompt, wrong, m.config.vocab_size)
    jac = m.generate(**kwargs, max_new_tokens=30, **options, eos_token_id=eos, decoding="jacobi", horizon=8,
                     per_row=False, init=oracle.init)  # fmt: skip
    assert same(ar, jac)
    first_passes = [commits[0] for commits in _per_block(jac.jacobi)]
    assert len(first_passes) == 4 and min(first_passes[1:]) > 1, "the finished row held a later block back"


def _per_block(stats) -> list[list[int]]:
    """The commits of each block's passes."""
    out, start = [], 0
    for passes in stats.iterations:
        out.append(stats.accepted_per_iteration[start : start + passes])
        start += passes
    return out


def test_fixed_tokens_of_a_joint_batch_with_finished_rows():
    """The whole answer as the warm start: one pass per block and not one fixed token (nothing was right while
    an earlier token was wrong), finished rows included; a constant-logits batch fixes a known number."""
    m, kwargs, eos, ends = _batch_with_staggered_eos("llama")
    tokens_only = {"do_sample": False, "return_dict_in_generate": True, "eos_token_id": eos, "max_new_tokens": 30}
    ar = m.generate(**kwargs, **tokens_only)
    answer = answer_of(ar, kwargs["input_ids"].shape[1], 30)
    jac = m.generate(**kwargs, **tokens_only, decoding="jacobi", horizon=8, per_row=False, init=answer)
    assert same(ar, jac) and jac.jacobi.fixed_tokens == 0
    assert len(jac.jacobi.iterations) == 4 and max(jac.jacobi.iterations) <= 2  # a row's EOS can cost a pass

    constant = pg.enable(constant_logits_model("llama"))
    token = int(constant.get_output_embeddings().bias.argmax())
    batch = inputs(constant, seed=22, batch_size=3, prompt_len=6, padding=True)
    guesses = torch.full((3, 21), token)
    guesses[:, 6] = token + 1  # wrong at generated index 6: the 14 tokens after it are right before their prefix
    out = constant.generate(**batch, max_new_tokens=21, do_sample=False, return_dict_in_generate=True,
                            eos_token_id=[], decoding="jacobi", per_row=False, init=guesses)  # fmt: skip
    assert out.jacobi.accepted_per_iteration == [6, 14] and out.jacobi.fixed_tokens == 3 * 14
