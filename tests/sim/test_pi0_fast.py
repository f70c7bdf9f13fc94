"""Jacobi decoding of LeRobot's pi0_fast gives the action tokens of pi0_fast's own greedy loop.

The policy is a random, reduced pi0_fast built offline (local tokenizer stand-ins, a shrunk PaliGemma; see
``pdvla_generate.lerobot.pi0_fast_tiny``), with sharp weights so that a wrong mask or position changes tokens.
"""

import os
import types

import pytest
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from pdvla_generate.jacobi import JacobiOptions  # noqa: E402
from pdvla_generate.lerobot.pi0_fast import (  # noqa: E402
    END_OF_ACTION,
    JacobiSampleActions,
    Pi0FastBlocks,
    enable_jacobi,
    is_jacobi_enabled,
    sampler_inputs,
)
from pdvla_generate.lerobot.pi0_fast_tiny import build_tiny_pi0_fast, random_batch  # noqa: E402
from pdvla_generate.stats import last_stats  # noqa: E402

STEPS = 16
SEEDS = (0, 1, 2)


@pytest.fixture(scope="module")
def policy(tmp_path_factory):
    return build_tiny_pi0_fast(tmp_path_factory.mktemp("pi0_fast"), max_decoding_steps=STEPS, end_bias=4.0)


def decode_inputs(policy, seed):
    return sampler_inputs(policy, random_batch(policy, 3, seed))


def own_tokens(policy, seed):
    enable_jacobi(policy, decoding="autoregressive")
    return policy.model.sample_actions_fast_kv_cache(*decode_inputs(policy, seed), max_decoding_steps=STEPS)


def jacobi_tokens(policy, seed, **options):
    enable_jacobi(policy, **options)
    try:
        return policy.model.sample_actions_fast_kv_cache(*decode_inputs(policy, seed), max_decoding_steps=STEPS)
    finally:
        enable_jacobi(policy, decoding="autoregressive")


@pytest.fixture(scope="module")
def reference(policy):
    return {seed: own_tokens(policy, seed) for seed in SEEDS}


@pytest.mark.parametrize("horizon", [1, 4, None])
def test_tokens_match_own_greedy_loop(policy, reference, horizon):
    for seed in SEEDS:
        assert torch.equal(jacobi_tokens(policy, seed, horizon=horizon), reference[seed]), seed


@pytest.mark.parametrize("init", ["pad", "repeat"])
def test_every_init_gives_the_same_tokens(policy, reference, init):
    assert torch.equal(jacobi_tokens(policy, 0, horizon=6, init=init), reference[0])


def test_batch_wide_stop_is_reproduced(policy, reference):
    """pi0_fast stops when every row has emitted "|"; earlier rows keep real tokens, the rest is zero-filled."""
    end = policy._paligemma_tokenizer.convert_tokens_to_ids(END_OF_ACTION)
    stopped = [s for s in SEEDS if bool((reference[s] == 0).all(dim=0).any())]
    assert stopped, "the tiny policy no longer stops early: raise end_bias so the stopping rule stays tested"
    seed = stopped[0]
    tokens = reference[seed]
    first_end = (tokens == end).int().argmax(dim=1)
    assert int(first_end.min()) < int(first_end.max()), "rows should end at different steps"
    assert torch.equal(jacobi_tokens(policy, seed, horizon=5), tokens)
    stats = last_stats(policy.model)
    assert stats.new_tokens == int(first_end.max()) + 1 < STEPS


def _staggered_ends(policy, reference):
    """A seed whose three rows first emit "|" at three different steps, and those steps per row."""
    end = policy._paligemma_tokenizer.convert_tokens_to_ids(END_OF_ACTION)
    for seed in SEEDS:
        hits = reference[seed] == end
        if bool(hits.any(dim=1).all()):
            ends = hits.int().argmax(dim=1).tolist()
            if len(set(ends)) == len(ends) == 3:
                return seed, ends
    raise AssertionError("no seed ends its rows at three different steps: change SEEDS or end_bias")


def test_rows_end_at_different_steps_inside_one_pass(policy, reference):
    """Warm start with the answer: one pass commits the chunk, and every row's "|" falls inside it."""
    seed, ends = _staggered_ends(policy, reference)
    assert torch.equal(jacobi_tokens(policy, seed, init=reference[seed]), reference[seed])
    assert last_stats(policy.model).accepted_per_iteration == [max(ends)]  # gen 1..last "|" in one pass


def test_rows_that_ended_keep_holding_their_guesses_to_account(policy, reference):
    """pi0_fast stops batch-wide: a row past its "|" still decodes real tokens, so a wrong guess there
    must limit the pass (stopping rows one by one would commit that row's unconverged tokens)."""
    seed, ends = _staggered_ends(policy, reference)
    early, middle, last = sorted(ends)
    row = ends.index(early)
    guesses = reference[seed].clone()
    guesses[row, middle] = guesses[row, middle] + 1  # after the row's "|", before the batch stops
    assert torch.equal(jacobi_tokens(policy, seed, init=guesses), reference[seed])
    commits = last_stats(policy.model).accepted_per_iteration
    assert commits[0] == middle, "the first pass ends at the wrong guess, with two rows' '|' inside it"
    assert sum(commits) == last


class NonCausalWindow(Pi0FastBlocks):
    """A broken verifier: window tokens see the guesses after them."""

    def mask(self, past, r):
        mask = super().mask(past, r)
        mask[:, :, past:] = True
        return mask


class PositionsIgnorePadding(Pi0FastBlocks):
    """A broken verifier: positions count the cache slots, prompt padding included."""

    def positions(self, past, r):
        return torch.arange(past, past + r).expand(self.prefix_pad.shape[0], r)


@pytest.mark.parametrize("broken", [NonCausalWindow, PositionsIgnorePadding])
def test_negative_control_broken_window_differs(policy, reference, broken):
    sampler = JacobiSampleActions(policy.model, JacobiOptions(horizon=8), blocks=broken)
    differs = [
        not torch.equal(sampler(*decode_inputs(policy, s), max_decoding_steps=STEPS), reference[s]) for s in SEEDS
    ]
    assert any(differs)


def test_select_action_and_chunks_unchanged(policy):
    batch = random_batch(policy, 2, seed=5)
    enable_jacobi(policy, decoding="autoregressive")
    expected_chunk = policy.predict_action_chunk(batch)
    policy.reset()
    expected_steps = [policy.select_action(batch) for _ in range(policy.config.n_action_steps + 1)]
    enable_jacobi(policy, horizon=4)
    try:
        assert is_jacobi_enabled(policy)
        assert torch.equal(policy.predict_action_chunk(batch), expected_chunk)
        policy.reset()
        steps = [policy.select_action(batch) for _ in range(policy.config.n_action_steps + 1)]
        assert all(torch.equal(a, b) for a, b in zip(steps, expected_steps, strict=True))
        assert last_stats(policy.model).horizon == 4
    finally:
        enable_jacobi(policy, decoding="autoregressive")
    assert not is_jacobi_enabled(policy)


def test_bad_input_is_refused(policy):
    with pytest.raises(ValueError, match="horizon must be >= 1"):
        enable_jacobi(policy, horizon=0)
    with pytest.raises(ValueError, match="unknown decoding"):
        enable_jacobi(policy, decoding="beam")
    with pytest.raises(TypeError, match="pi0_fast"):
        enable_jacobi(types.SimpleNamespace(config=policy.config))
    with pytest.raises(ValueError, match="init_token_ids holds ids outside"):
        enable_jacobi(policy, init_token_ids=[10**7])
    sampler = JacobiSampleActions(policy.model, JacobiOptions())
    with pytest.raises(ValueError, match="temperature"):
        sampler(*decode_inputs(policy, 0), max_decoding_steps=STEPS, temperature=0.7)
    for name, value, message in [("temperature", 0.5, "samples"), ("use_kv_cache", False, "use_kv_cache")]:
        old = getattr(policy.config, name)
        setattr(policy.config, name, value)
        try:
            with pytest.raises(ValueError, match=message):
                enable_jacobi(policy)
        finally:
            setattr(policy.config, name, old)
    assert not is_jacobi_enabled(policy)


def test_benchmark_replaces_only_pi0_fast_records():
    from pdvla_generate.bench.pi0_fast import merge_records

    existing = {"machine": {"device": "x"}, "runs": [{"method": "jacobi"}, {"policy": "pi0_fast", "method": "old"}]}
    merged = merge_records(existing, [{"policy": "pi0_fast", "method": "new"}])
    assert merged["machine"] == {"device": "x"}
    assert merged["runs"] == [{"method": "jacobi"}, {"policy": "pi0_fast", "method": "new"}]
    assert set(merge_records(None, [])) == {"machine", "runs"}


def test_environment_variable_turns_jacobi_on_for_policies_lerobot_builds(tmp_path):
    """lerobot-eval builds its policy itself; $PDVLA_PI0_FAST (read when the plugin loads) still applies."""
    from pdvla_generate.lerobot.pi0_fast import disable_from_environment, enable_from_environment

    with pytest.raises(ValueError, match="options are horizon"):
        enable_from_environment({"PDVLA_PI0_FAST": "jacobi:depth=3"})
    assert not enable_from_environment({})
    try:
        assert enable_from_environment({"PDVLA_PI0_FAST": "jacobi:horizon=4,init=pad"})
        built = build_tiny_pi0_fast(tmp_path, max_decoding_steps=STEPS, end_bias=4.0)
        assert is_jacobi_enabled(built) and built.model.sample_actions_fast_kv_cache.options.horizon == 4
    finally:
        disable_from_environment()
    assert not is_jacobi_enabled(build_tiny_pi0_fast(tmp_path / "again", max_decoding_steps=STEPS))
