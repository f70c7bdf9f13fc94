"""The checkpoint that ships with the repository (what ``pdvla sim demo`` evaluates): it loads through
LeRobot's own loader and, in closed loop, Jacobi decoding gives the AR actions step for step."""

from pathlib import Path

import pytest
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
