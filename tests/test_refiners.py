"""Guesses between passes (n-gram pool, smooth-motion extrapolation): what they propose, by hand."""

from __future__ import annotations

import pytest
import torch

from pdvla_generate.guesses import NgramPool, StepExtrapolation


def test_ngram_pool_proposes_what_followed_the_same_key_at_the_same_place() -> None:
    pool = NgramPool(key_length=2)
    pool.observe([5, 6, 7, 8, 9])
    assert pool.propose([5, 6], 3) == [7, 8, 9]
    assert pool.propose([1, 5, 6], 3) == []  # same tokens, other position: positional keys differ
    assert NgramPool(key_length=2, positional=False).propose([1, 5, 6], 3) == []
    loose = NgramPool(key_length=2, positional=False)
    loose.observe([5, 6, 7, 8, 9])
    assert loose.propose([1, 5, 6], 2) == [7, 8]
    pool.observe([5, 6, 1, 2])  # newest continuation wins
    assert pool.propose([5, 6], 5) == [1, 2]
    with pytest.raises(ValueError, match="key_length"):
        NgramPool(key_length=0)


def test_ngram_pool_rewrites_only_unsettled_guesses() -> None:
    pool = NgramPool(key_length=1)
    pool.observe([3, 4, 5, 6])
    sequence = torch.tensor([[0, 0, 3]])  # prompt of 2, then generated [3]
    block = torch.tensor([[9, 9, 9]])
    changed = torch.tensor([[True, False, True]])
    assert pool(sequence, 2, block, changed).tolist() == [[4, 9, 6]]
    assert NgramPool(key_length=1, only_changed=False)(sequence, 2, block, changed).tolist() == [[9, 9, 9]]
    everything = NgramPool(key_length=1, only_changed=False)
    everything.observe([3, 4, 5, 6])
    assert everything(sequence, 2, block, changed).tolist() == [[4, 5, 6]]


def test_ngram_pool_learns_from_trajectories() -> None:
    pool = NgramPool(key_length=1, trajectories=True)
    sequence = torch.tensor([[0, 3]])
    pool(sequence, 1, torch.tensor([[7, 8]]), torch.tensor([[True, True]]))
    assert pool.propose([3], 2) == [7, 8]


def test_step_extrapolation_continues_each_dimension() -> None:
    # 3 steps of D=2 action tokens in 100..199, then the end token 7
    ext = StepExtrapolation(action_dim=2, n_action_tokens=6, action_ids=(100, 199), end_token_id=7)
    sequence = torch.tensor([[1, 110, 150, 112, 151]])  # prompt [1], generated two steps
    block = torch.tensor([[0, 0, 0]])
    out = ext(sequence, 1, block, torch.ones_like(block, dtype=torch.bool))
    assert out.tolist() == [[114, 152, 7]]
    hold = StepExtrapolation(2, 6, (100, 199), 7, order=0)
    assert hold(sequence, 1, block, torch.ones_like(block, dtype=torch.bool)).tolist() == [[112, 151, 7]]
    edge = ext(torch.tensor([[1, 199, 150, 199 - 0, 151]]), 1, block, torch.ones_like(block, dtype=torch.bool))
    assert edge[0, 0] == 199  # clipped to the action ids
    settled = ext(sequence, 1, block, torch.zeros_like(block, dtype=torch.bool))
    assert settled.tolist() == [[0, 0, 0]]
    with pytest.raises(ValueError, match="order"):
        StepExtrapolation(2, 6, (100, 199), 7, order=2)


# ------------------------------------------------------------------------------------------------ in the engine

from helpers import ar_and_jacobi, inputs, model, same  # noqa: E402


@pytest.mark.parametrize("arch", ["llama", "gpt2", "llava"])
def test_refined_jacobi_still_equals_greedy(arch: str) -> None:
    m = model(arch)
    for seed in range(3):
        kwargs = inputs(m, seed=seed)
        pool = NgramPool(key_length=1, trajectories=True)
        pool.observe(torch.randint(3, 500, (40,)).tolist())
        ext = StepExtrapolation(action_dim=3, n_action_tokens=30, action_ids=(3, 500), end_token_id=2)
        for refine in (pool, ext):
            ar, jac = ar_and_jacobi(m, kwargs, max_new_tokens=31, horizon=16, refine=refine)
            assert same(ar, jac)


def test_the_engine_uses_the_refined_guesses() -> None:
    """A pool that has seen the greedy output solves the rest of the block in one more pass."""
    m = model("llama")
    kwargs = inputs(m, seed=4)
    n = kwargs["input_ids"].shape[1]
    ar, plain = ar_and_jacobi(m, kwargs, max_new_tokens=30, horizon=30, init="pad")
    pool = NgramPool(key_length=1, only_changed=False)
    pool.observe(ar.sequences[0, n:].tolist())
    _, refined = ar_and_jacobi(m, kwargs, max_new_tokens=30, horizon=30, init="pad", refine=pool)
    assert same(ar, refined)
    assert refined.jacobi.forward_passes <= 2 < plain.jacobi.forward_passes
