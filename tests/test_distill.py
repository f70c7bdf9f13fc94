"""Consistency distillation: the recorded Jacobi states, the batches built from them, and a fine-tune
after which Jacobi still reproduces the (new) model's greedy chunk."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_vla import SMALL, observations, synthetic

from pdvla_generate.chunking import IGNORE_INDEX
from pdvla_generate.vla import VLAConfig
from pdvla_generate.vla.distill_vla import ConsistencyCollator, collect_states, distill
from pdvla_generate.vla.train_vla import train


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory):
    config = VLAConfig(**SMALL)
    data = synthetic(64, config)
    out = tmp_path_factory.mktemp("base")
    return train(config, data, out, steps=60, lr=5e-3, batch_size=16, progress=False).policy, data


def test_states_are_jacobi_states_of_the_greedy_chunk(base) -> None:
    policy, data = base
    states = collect_states(policy, data.samples[:6], batch_size=3, progress=False)
    assert states, "the trained policy should give well-formed chunks"
    for item in states:
        sample = item.sample
        ar, _ = policy.predict_action_chunk(sample.images, sample.instruction, sample.state, decoding="autoregressive")
        assert np.allclose(policy.decode_tokens(np.asarray([item.fixed_point]))[0][0], ar)
        n = len(item.fixed_point)
        assert all(len(s) == n and s != item.fixed_point for s in item.states)
        # after pass j at least j + 1 tokens are right: a state's right prefix grows along the trajectory
        right = [next((k for k in range(n) if s[k] != item.fixed_point[k]), n) for s in item.states]
        assert right[0] >= 1 and all(r >= i + 1 for i, r in enumerate(right))


def test_consistency_batch_feeds_a_state_and_labels_the_fixed_point(base) -> None:
    policy, data = base
    states = collect_states(policy, data.samples[:4], progress=False)
    batch = ConsistencyCollator(policy)(states)
    assert set(batch) == {"supervised", "consistency"}
    part = batch["consistency"]
    for row, item in enumerate(states):
        labelled = part["labels"][row] != IGNORE_INDEX
        assert part["labels"][row][labelled].tolist() == item.fixed_point
        assert part["input_ids"][row][labelled].tolist() in item.states  # the chunk fed is one of its states


def test_distilled_policy_is_still_decoded_exactly(base, tmp_path) -> None:
    policy, data = base
    before = [p.detach().clone() for p in policy.model.parameters()]
    result = distill(policy, data.samples[:32], tmp_path, steps=15, batch_size=8, progress=False)
    distilled = result.policy
    assert (tmp_path / "final").exists() and len(result.losses) == 15 and np.isfinite(result.losses).all()
    assert any(not torch.equal(a, b) for a, b in zip(before, distilled.model.parameters()))
    for images, instruction, state in observations(4, distilled.config):
        options = {"on_malformed": "constrained"}
        ar, _ = distilled.predict_action_chunk(images, instruction, state, decoding="autoregressive", **options)
        jac, _ = distilled.predict_action_chunk(images, instruction, state, decoding="jacobi", **options)
        assert np.array_equal(ar, jac)


def test_distill_needs_samples(base, tmp_path) -> None:
    with pytest.raises(ValueError, match="needs samples"):
        distill(base[0], [], tmp_path, steps=1)
