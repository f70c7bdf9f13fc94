"""Per-row progress in a batch (``rows``) and the adaptive window (``horizon="auto"``, ``width``).

Each row commits its own accepted prefix, so a batch needs, per block, the passes of its slowest row
alone, not the passes of "what every row agrees on". The guesses are the greedy answer with a few wrong
cells per row (``NearAnswer``), which makes every row's pass pattern predictable (``expected_commits``
for the row alone) and makes rows accept different amounts in one pass, so the cache gets holes.
"""

from __future__ import annotations

import pytest
import torch
from helpers import NearAnswer, answer_of, expected_commits, first_index, inputs, model, same
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_multitoken import _batch_with_staggered_eos

import pdvla_generate as pg
from pdvla_generate import rows
from pdvla_generate import width as width_module
from pdvla_generate.rows import RowForward
from pdvla_generate.tiny import EOS_TOKEN_ID
from pdvla_generate.width import CallTimes, CommitRates, PassCost, WidthPolicy, candidate_widths

TOKENS = {"do_sample": False, "return_dict_in_generate": True}
WRONG = [(3, 9), (14,), (5, 6, 20)]  # per row: the rows converge at different passes


def row_by_row_passes(wrong, max_new: int, horizon: int, ends) -> int:
    """Passes of a batch decoded row by row: per block, the most any row needs alone."""
    per_row = [
        _blocks(expected_commits([cells], max_new, horizon, [end]), max_new, horizon) for cells, end in zip(wrong, ends)
    ]
    blocks = max(len(p) for p in per_row)
    return sum(max((p[b] if b < len(p) else 0) for p in per_row) for b in range(blocks))


def _blocks(commits: list[int], max_new: int, horizon: int) -> list[int]:
    """Split one row's commits into passes per block: blocks start at 1, 1 + h, ... (clipped to max_new)."""
    out, start, end = [], 1, min(1 + horizon, max_new)
    count = 0
    for take in commits:
        count += 1
        start += take
        if start >= end:
            out.append(count)
            count, end = 0, min(start + horizon, max_new)
    if count:
        out.append(count)
    return out


# the eager per-row path (``rows.RowForward``) and the compiled one (``static_rows.StaticRows``, traced with
# torch.compile's "eager" backend: Dynamo's graphs and guards without inductor's build)
PATHS = {"eager": {}, "compiled": {"compile": {"backend": "eager"}}}


def near_answer(m, kwargs, max_new: int, horizon, wrong, jacobi_options=None, **options):
    """AR (``options``), then Jacobi from the near-answer guesses (``options`` and ``jacobi_options``); the
    Jacobi run's keywords, to run it again."""
    prompt = kwargs["input_ids"].shape[1]
    ar = m.generate(**kwargs, max_new_tokens=max_new, **TOKENS, **options)
    oracle = NearAnswer(answer_of(ar, prompt, max_new), prompt, wrong, m.config.get_text_config().vocab_size)
    run = dict(max_new_tokens=max_new, **TOKENS, **options, decoding="jacobi", horizon=horizon, **oracle.options())
    run.update(jacobi_options or {})
    return ar, m.generate(**kwargs, **run), run


@pytest.fixture
def path(request):
    """A per-row path; the compiled one starts and ends with Dynamo's caches empty."""
    torch._dynamo.reset()
    yield PATHS[request.param]
    torch._dynamo.reset()


@pytest.mark.parametrize("path", list(PATHS), indirect=True)
@pytest.mark.parametrize("arch", ["llama", "gpt2", "qwen2", "llava", "gemma"])
@pytest.mark.parametrize("horizon", [30, 8])
def test_each_row_needs_only_its_own_passes(arch, horizon, path):
    m = model(arch)
    kwargs = inputs(m, seed=11, batch_size=3, prompt_len=9, padding=True)
    ar, jac, run = near_answer(m, kwargs, 30, horizon, WRONG, path)
    assert same(ar, jac)
    assert jac.jacobi.per_row and jac.jacobi.joint_reason is None
    ends = first_index(ar.sequences[:, kwargs["input_ids"].shape[1] :], EOS_TOKEN_ID)
    assert jac.jacobi.forward_passes == row_by_row_passes(WRONG, 30, horizon, ends)
    joint = m.generate(**kwargs, **{**run, "per_row": False})
    assert same(ar, joint) and not joint.jacobi.per_row
    assert joint.jacobi.accepted_per_iteration == expected_commits(WRONG, 30, horizon, ends)
    assert jac.jacobi.forward_passes < joint.jacobi.forward_passes, "the joint batch waits for every row"
    assert jac.jacobi.tokens_fed < joint.jacobi.tokens_fed, "converged rows must leave the forward"


@pytest.mark.parametrize("path", list(PATHS), indirect=True)
@pytest.mark.parametrize("arch", ["llama", "qwen2"])
def test_rows_ending_at_their_eos_leave_the_batch(arch, path):
    m, kwargs, eos, ends = _batch_with_staggered_eos(arch)
    wrong = [(3,), (25,), (3, 26)]
    ar, jac, _ = near_answer(m, kwargs, 30, 30, wrong, path, eos_token_id=eos)
    assert same(ar, jac) and jac.jacobi.per_row
    assert jac.jacobi.forward_passes == row_by_row_passes(wrong, 30, 30, ends)


def test_holes_are_masked_and_skipped_by_the_positions(monkeypatch):
    """Negative controls: positions that count the holes, or holes left visible, change the output."""
    m = model("llama")
    kwargs = inputs(m, seed=11, batch_size=3, prompt_len=9, padding=True)
    ar, jac, run = near_answer(m, kwargs, 30, 30, WRONG)
    assert same(ar, jac)
    keep = RowForward.keep

    def positions_count_holes(self, accepted, fed, longest=None):
        keep(self, accepted, fed, longest)
        self.next_position = self.next_position - accepted + int(accepted.max())

    monkeypatch.setattr(RowForward, "keep", positions_count_holes)
    assert not same(ar, m.generate(**kwargs, **run))

    def holes_visible(self, accepted, fed, longest=None):
        keep(self, accepted, fed, longest)
        self.mask[:, -int(accepted.max()) :] = 1

    monkeypatch.setattr(RowForward, "keep", holes_visible)
    assert not same(ar, m.generate(**kwargs, **run))


@pytest.mark.parametrize("arch", ["llama", "gpt2", "llava"])
def test_squeezing_the_holes_out_keeps_the_output(arch, monkeypatch):
    """Compaction after every pass (the cache then holds no hole); a compaction that loses the slot order fails."""
    m = model(arch)
    kwargs = inputs(m, seed=11, batch_size=3, prompt_len=9, padding=True)
    ar, _, run = near_answer(m, kwargs, 30, 30, WRONG)
    compact = RowForward.compact
    sizes = []

    def always(self):
        compact(self)
        sizes.append((self.slots, int(self.mask.sum(-1).max())))

    monkeypatch.setattr(rows, "COMPACT_WASTE", 0.0)
    monkeypatch.setattr(RowForward, "compact", always)
    assert same(ar, m.generate(**kwargs, **run))
    assert sizes and all(slots == longest for slots, longest in sizes)

    def shuffled(self):
        always(self)
        for layer in self.cache.layers:  # the kept slots in the wrong order: positions and keys no longer agree
            layer.keys, layer.values = layer.keys.flip(2), layer.values.flip(2)

    monkeypatch.setattr(RowForward, "compact", shuffled)
    assert not same(ar, m.generate(**kwargs, **run))


@pytest.mark.parametrize("arch", ["llama", "llava"])
def test_processors_see_each_rows_own_prefix(arch):
    m = model(arch)
    kwargs = inputs(m, seed=12, batch_size=3, prompt_len=8, padding=True)
    options = {"repetition_penalty": 1.7, "no_repeat_ngram_size": 3, "min_new_tokens": 6}
    ar, jac, _ = near_answer(m, kwargs, 26, 26, WRONG, **options)
    assert same(ar, jac) and jac.jacobi.per_row
    assert max(jac.jacobi.accepted_per_iteration) > 1


def test_joint_reasons():
    cases = {
        "paligemma": ("token_type_ids", "prefix-LM mask"),  # the second before transformers 5.27
        "mistral": ("sliding-window",),
    }
    for arch, reasons in cases.items():
        m = model(arch)
        kwargs = inputs(m, seed=1, batch_size=2, padding=True)
        out = m.generate(**kwargs, max_new_tokens=8, **TOKENS, decoding="jacobi")
        assert not out.jacobi.per_row and any(r in out.jacobi.joint_reason for r in reasons), out.jacobi
    m = model("llama")
    kwargs = inputs(m, seed=1, batch_size=2, padding=True)
    scored = m.generate(**kwargs, max_new_tokens=8, **TOKENS, output_scores=True, decoding="jacobi")
    assert "token by token" in scored.jacobi.joint_reason
    assert m.generate(**kwargs, max_new_tokens=8, **TOKENS, decoding="jacobi").jacobi.per_row


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 10_000),
    batch=st.integers(2, 4),
    max_new=st.integers(2, 30),
    horizon=st.integers(2, 32),
    wrong=st.lists(st.lists(st.integers(1, 29), max_size=4), min_size=4, max_size=4),
    arch=st.sampled_from(["llama", "gpt2"]),
)
def test_property_row_by_row_equals_greedy(seed, batch, max_new, horizon, wrong, arch):
    m = model(arch)
    kwargs = inputs(m, seed=seed, batch_size=batch, padding=True)
    cells = [[c for c in row if c < max_new] for row in wrong[:batch]]
    ar, jac, _ = near_answer(m, kwargs, max_new, horizon, cells)
    assert same(ar, jac)
    ends = first_index(ar.sequences[:, kwargs["input_ids"].shape[1] :], EOS_TOKEN_ID)
    if max_new > 1:
        assert jac.jacobi.forward_passes == row_by_row_passes(cells, max_new, horizon, ends)


# ------------------------------------------------------------------------------------------------
# horizon="auto"
# ------------------------------------------------------------------------------------------------


def test_candidate_widths_and_pass_cost():
    assert candidate_widths(21) == [1, 2, 4, 8, 16, 21]
    assert candidate_widths(1) == [1]
    cost = PassCost([4, 8, 16], [1.0, 1.0, 3.0])
    assert cost(2) == 1.0 and cost(8) == 1.0 and cost(12) == 2.0 and cost(20) == 4.0
    with pytest.raises(ValueError, match="as many timings"):
        PassCost([1, 2], [1.0])


def test_commit_rates_learn_per_width():
    rates = CommitRates()
    assert rates.rate(1) == 1.0 and rates.rate(8) == 4.0  # prior: half the width
    rates.observe(8, torch.tensor([8, 8, 0]), torch.tensor([6, 2, 0]))  # the idle row does not count
    assert rates.seen(8) == 2 and rates.rate(8) == (8 + 4) / 3


def _tried(rates: CommitRates, widths, rate: float) -> None:
    for w in widths:
        rates.observe(w, torch.full((8,), w), torch.full((8,), max(1, int(rate * w))))


def test_width_policy_explores_then_picks_the_cheapest_per_token():
    widths = candidate_widths(21)
    rates = CommitRates()
    policy = WidthPolicy(PassCost([1, 64], [1.0, 64.0]), rates, widths)
    assert policy.cap(torch.tensor([21, 21]), 0).tolist() == [21, 21], "an untried width is tried first"
    assert rates.seen(1) == float("inf"), "one token per pass commits one: it needs no trial"
    _tried(rates, widths, 0.5)
    steep = WidthPolicy(PassCost([1, 64], [1.0, 64.0]), rates, widths)  # a pass costs its tokens
    assert steep.cap(torch.tensor([21, 21]), 0).tolist() == [1, 1]
    flat = WidthPolicy(PassCost([1, 64], [1.0, 1.0]), rates, widths)  # a pass costs the same at any width
    assert flat.cap(torch.tensor([21, 5, 0]), 0).tolist() == [21, 5, 0]
    assert flat.cap(torch.tensor([3, 5, 0]), 1).tolist() == [3, 5, 0], "the width holds for the whole block"
    assert flat.chosen == [21, 21]


def test_width_policy_corrects_its_table_with_timed_calls():
    widths = candidate_widths(21)
    rates = CommitRates()
    _tried(rates, widths, 0.5)  # rate(w): about w / 2 tokens per pass
    times = CallTimes()
    policy = WidthPolicy(PassCost([1, 8, 64], [1.0, 1.0, 64.0]), rates, widths, times)  # flat up to 8 tokens
    assert policy.best(1, 21) == 8, "untimed: the table's choice"
    times.observe_rows(8, decode_s=12.0, prefill_s=2.0, row_tokens=20, passes=4, forward_s=4.0)  # 2 s a pass more
    assert times.overhead() == 2.0 and times.get(8) == 0.6
    assert policy.best(1, 21) == 1, "then one token per pass, to time the reference"
    times.observe_greedy(seconds=600.0, row_tokens=20)  # the first one-token call (it may compile): not timed
    assert times.get(1) is None and policy.best(1, 21) == 1, "a compile must not rule one token per pass out"
    times.observe_greedy(seconds=12.0, row_tokens=20)  # its prefill (2 s) comes off: 0.5 s a token
    assert times.get(1) == 0.5
    assert policy.best(1, 21) == 1, "timed, one token per pass beats the timed width 8"
    times.observe_greedy(seconds=62.0, row_tokens=20)  # medians of the newest timings: 1.75 s a token
    # untimed widths: the table plus 2 s per pass; 16 costs (10 + 2) / rate(16) = 12 / 8 = 1.5 s a token
    assert policy.best(1, 21) == 8
    assert policy.forward_seconds(4, 32) == 4.0 and policy.forward_seconds(0, 0) == 0.0


@pytest.mark.parametrize("arch", ["llama", "gpt2", "llava"])
@pytest.mark.parametrize("cost", ["steep", "flat", "measured"])
def test_auto_horizon_is_exact(arch, cost, monkeypatch):
    m = model(arch)
    width_module._POLICIES.pop(m, None)
    costs = {"steep": PassCost([1, 1000], [1.0, 1000.0]), "flat": PassCost([1, 1000], [1.0, 1.0])}
    if cost in costs:
        monkeypatch.setattr(PassCost, "measure", classmethod(lambda cls, *a, **k: costs[cost]))
        rates = CommitRates()
        _tried(rates, candidate_widths(29), 0.5)
        width_module._POLICIES[m] = {"rates": rates, "costs": {}, "times": {}}
    kwargs = inputs(m, seed=13, batch_size=3, prompt_len=9, padding=True)
    ar, jac, _ = near_answer(m, kwargs, 30, "auto", WRONG)
    width_module._POLICIES.pop(m, None)
    assert same(ar, jac)
    widths = jac.jacobi.widths
    assert len(widths) == jac.jacobi.forward_passes
    assert jac.jacobi.per_row == (cost != "steep")
    if cost == "steep":  # the plain one-token loop: AR's cost
        assert set(widths) == {1} and "one token per pass" in jac.jacobi.joint_reason
        assert jac.jacobi.forward_passes == jac.sequences.shape[1] - kwargs["input_ids"].shape[1] - 1
    if cost == "flat":
        assert widths[0] == 29, "the whole open block when a pass costs the same at any width"


def test_auto_horizon_one_row_and_unsupported_models():
    m = model("llama")
    kwargs = inputs(m, seed=3)
    ar = m.generate(**kwargs, max_new_tokens=20, **TOKENS)
    jac = m.generate(**kwargs, max_new_tokens=20, **TOKENS, decoding="jacobi", horizon="auto")
    assert same(ar, jac) and jac.jacobi.per_row and jac.jacobi.widths
    p = model("paligemma")
    kwargs = inputs(p, seed=3, batch_size=2, padding=True)
    ar = p.generate(**kwargs, max_new_tokens=20, **TOKENS)
    jac = p.generate(**kwargs, max_new_tokens=20, **TOKENS, decoding="jacobi", horizon="auto")
    assert same(ar, jac) and not jac.jacobi.per_row and jac.jacobi.widths == []
    with pytest.raises(ValueError, match="'auto'"):
        m.generate(**inputs(m), max_new_tokens=4, decoding="jacobi", horizon="fast")


def test_auto_hands_a_one_token_batch_to_transformers_greedy_loop(monkeypatch):
    """Once auto knows one token per pass is cheapest for a batch size, the next call is generate's own loop."""
    import pdvla_generate.fixed_point as fixed_point
    import pdvla_generate.rows as rows

    m = model("qwen2")
    rates = CommitRates()
    _tried(rates, [*candidate_widths(20), 19], 0.5)
    width_module._POLICIES[m] = {"rates": rates, "costs": {}, "times": {}}
    monkeypatch.setattr(PassCost, "measure", classmethod(lambda cls, *a, **k: PassCost([1, 1000], [1.0, 1000.0])))
    kwargs = inputs(m, seed=14, batch_size=3, padding=True)
    options = dict(max_new_tokens=20, **TOKENS, decoding="jacobi", horizon="auto")
    first = m.generate(**kwargs, **options)  # measures the pass cost, then decodes one token per pass itself
    assert "one token per pass" in first.jacobi.joint_reason and "greedy" not in first.jacobi.joint_reason
    loops = []
    monkeypatch.setattr(fixed_point, "solve_blocks", lambda *a, **k: loops.append("joint"))
    monkeypatch.setattr(rows, "solve_rows", lambda *a, **k: loops.append("rows"))
    second = m.generate(**kwargs, **options)
    width_module._POLICIES.pop(m, None)
    assert "greedy loop" in second.jacobi.joint_reason and loops == []
    ar = m.generate(**kwargs, max_new_tokens=20, **TOKENS)
    assert same(ar, first) and same(ar, second)
    assert second.jacobi.forward_passes == second.sequences.shape[1] - kwargs["input_ids"].shape[1] - 1
    assert pg.last_stats(m) is second.jacobi


def test_rows_that_converged_an_earlier_block_wait_for_it():
    """Blocks shorter than the output: a row done with its block is fed nothing it keeps until the block ends."""
    m = model("llama")
    kwargs = inputs(m, seed=11, batch_size=3, prompt_len=9, padding=True)
    ar, jac, _ = near_answer(m, kwargs, 30, 10, [(), (4, 7), (2,)])
    assert same(ar, jac) and jac.jacobi.per_row
    assert all(a >= 1 for a in jac.jacobi.accepted_per_iteration), "every pass commits for the rows it feeds"
    assert len(jac.jacobi.iterations) == 3


def test_a_warm_start_gives_each_row_its_own_guesses():
    """A tensor warm start whose rows differ (each row's answer, wrong at its own cells): row by row each row
    needs only its own passes, jointly the batch commits exactly the predicted pattern."""
    m = model("llama")
    kwargs = inputs(m, seed=11, batch_size=3, prompt_len=9, padding=True)
    prompt = kwargs["input_ids"].shape[1]
    ar = m.generate(**kwargs, max_new_tokens=30, **TOKENS)
    oracle = NearAnswer(answer_of(ar, prompt, 30), prompt, WRONG, m.config.vocab_size)
    assert not torch.equal(oracle.guesses[0], oracle.guesses[1]), "the rows' guesses must differ"
    ends = first_index(ar.sequences[:, prompt:], EOS_TOKEN_ID)
    run = dict(max_new_tokens=30, **TOKENS, decoding="jacobi", init=oracle.guesses, refine=oracle.refine)
    jac = m.generate(**kwargs, **run)
    assert same(ar, jac) and jac.jacobi.per_row
    assert jac.jacobi.forward_passes == row_by_row_passes(WRONG, 30, 30, ends)
    joint = m.generate(**kwargs, **run, per_row=False)
    assert same(ar, joint) and joint.jacobi.accepted_per_iteration == expected_commits(WRONG, 30, 30, ends)
