"""The checkpoint that ships with the repository (what ``pdvla sim demo`` evaluates): it loads through
LeRobot's own loader and, in closed loop, Jacobi decoding gives the AR actions step for step."""

from pathlib import Path

import pytest
import torch
from lerobot.policies.factory import get_policy_class
from lerobot.utils.import_utils import register_third_party_plugins

from pdvla_generate.sim.cli import SHIPPED_CHECKPOINT
from pdvla_generate.sim.evaluate import Setting, evaluate
from pdvla_generate.sim.so101 import make_so101_env

pytestmark = pytest.mark.skipif(not (SHIPPED_CHECKPOINT / "config.json").exists(), reason="no shipped checkpoint")


def test_shipped_checkpoint_gives_ar_actions_with_jacobi_in_closed_loop():
    register_third_party_plugins()  # as LeRobot's scripts do: finds the installed lerobot_policy_pdvla
    policy = get_policy_class("pdvla").from_pretrained(str(SHIPPED_CHECKPOINT))
    n = policy.config.chunk_size * policy.config.action_dim + 1
    settings = [
        Setting("autoregressive", chunk_size=5),
        Setting("jacobi", n, "random", 5),
        Setting("jacobi", n, "warm_start", 5),
        Setting("jacobi", n, "warm_start_extrapolate", 5, "ngram"),
    ]
    records = evaluate(policy, lambda: make_so101_env(64, max_steps=60), "so101", settings, [0, 1], progress=False)
    assert [r["same_actions_as_ar"] for r in records] == [None, True, True, True]
    assert records[3]["refine"] == "ngram" and policy._pool is not None and policy._pool.table
    # a trained model converges early: fewer passes than AR
    assert records[1]["forward_passes_per_chunk"] < records[0]["forward_passes_per_chunk"]


def test_shipped_checkpoint_is_small_enough_to_ship():
    assert sum(p.stat().st_size for p in Path(SHIPPED_CHECKPOINT).iterdir()) < 5_000_000


def test_temporal_ensembling_averages_chunks_and_keeps_jacobi_exact():
    register_third_party_plugins()
    policy = get_policy_class("pdvla").from_pretrained(str(SHIPPED_CHECKPOINT))
    settings = [
        Setting("autoregressive", temporal_ensemble=0.01),
        Setting("jacobi", None, "warm_start", None, "ngram", 0.01),
    ]
    records = evaluate(policy, lambda: make_so101_env(64, max_steps=12), "so101", settings, [3], progress=False)
    assert records[1]["same_actions_as_ar"] and records[0]["chunks"] == records[0]["avg_episode_length"] == 12
    # the first step has one chunk to average; later steps mix several chunks' predictions
    policy.reset()
    env = make_so101_env(64, max_steps=12)
    try:
        obs, _ = env.reset(seed=3)
        from pdvla_generate.sim.evaluate import policy_batch

        batch = policy_batch(obs, env.task)
        chunk = policy.predict_action_chunk(batch)
        policy.reset()
        assert torch.allclose(policy.select_action(batch), chunk[:, 0])
        w = torch.exp(-0.01 * torch.arange(2.0))  # ACT's weights: the older prediction weighs most
        expected = (w[0] * chunk[:, 1] + w[1] * chunk[:, 0]) / w.sum()  # same observation, same chunk again
        assert torch.allclose(policy.select_action(batch), expected, atol=1e-6)
    finally:
        env.close()


ALOHA_CHECKPOINT = Path(__file__).resolve().parents[2] / "checkpoints" / "aloha_pdvla"


def test_shipped_aloha_checkpoint_transfers_the_cube_with_both_decodings():
    """A whole 300-step handover (seed 0, one of its successes in the 50-seed evaluation): the policy
    succeeds, and Jacobi with a warm start gives the AR actions at every step."""
    pytest.importorskip("gym_aloha")
    from pdvla_generate.sim.aloha import make_aloha_env

    policy = get_policy_class("pdvla").from_pretrained(str(ALOHA_CHECKPOINT))
    assert policy.config.state_noise > 0  # trained with noise on the joint state (the recipe)
    settings = [Setting("autoregressive"), Setting("jacobi", None, "warm_start")]
    records = evaluate(policy, make_aloha_env, "aloha", settings, [0], progress=False)
    assert [r["success_rate"] for r in records] == [1.0, 1.0]
    assert records[1]["same_actions_as_ar"] is True
    assert records[1]["forward_passes_per_chunk"] < records[0]["forward_passes_per_chunk"] / 3
    assert sum(p.stat().st_size for p in ALOHA_CHECKPOINT.iterdir()) < 5_000_000
