"""The benchmark harness: decoders behind one interface, exactness checks that can fail, pass windows
rebuilt from the engine's counters, the pass-cost projection and the report files."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from helpers import inputs, model
from test_vla import SMALL, synthetic

from pdvla_generate.bench.methods import Assisted, Context, Greedy, Jacobi, PromptLookup
from pdvla_generate.bench.replay import Observation
from pdvla_generate.bench.scaling import (
    Roofline,
    chunk_cost,
    interpolate,
    pass_cost,
    projected_speedups,
)
from pdvla_generate.bench.speed_report import summarise, write_report
from pdvla_generate.bench.trials import run, warm_starts, window_sizes
from pdvla_generate.compat import cache_key
from pdvla_generate.guesses import NgramPool
from pdvla_generate.vla import VLAConfig, shifted_chunk
from pdvla_generate.vla.train_vla import train


@pytest.fixture(scope="module")
def trained_policy(tmp_path_factory: pytest.TempPathFactory):
    config = VLAConfig(**SMALL)
    out = tmp_path_factory.mktemp("bench")
    return train(config, synthetic(64, config), out, steps=60, lr=5e-3, batch_size=16, progress=False).policy


def _observations(policy, n: int = 4) -> list[Observation]:
    data = synthetic(n, policy.config, seed=5)
    return [
        Observation(i // 2, (i % 2) * 5, list(s.images), s.instruction, s.state) for i, s in enumerate(data.samples)
    ]


# ------------------------------------------------------------------------------------------------ windows


class _WindowRecorder:
    """Tokens fed to the model at each forward call (the engine's real windows)."""

    def __init__(self, m: torch.nn.Module) -> None:
        self.widths: list[int] = []
        self.handle = m.register_forward_pre_hook(self.hook, with_kwargs=True)

    def hook(self, module, args, kwargs) -> None:
        ids = kwargs.get("input_ids", args[0] if args else None)
        self.widths.append(int(ids.shape[1]))


@pytest.mark.parametrize("horizon", [1, 4, 7, 16, 36])
def test_window_sizes_match_the_windows_the_engine_feeds(horizon: int) -> None:
    m = model("llama")
    recorder = _WindowRecorder(m)
    try:
        out = m.generate(
            **inputs(m, seed=horizon),
            max_new_tokens=37,
            do_sample=False,
            return_dict_in_generate=True,
            decoding="jacobi",
            horizon=horizon,
        )
    finally:
        recorder.handle.remove()
    stats = out.jacobi
    assert window_sizes(stats.accepted_per_iteration, horizon, 37) == recorder.widths[1:]  # [0] is the prefill


def test_window_sizes_by_hand() -> None:
    assert window_sizes([1] * 4, 4, 5) == [4, 3, 2, 1]
    assert window_sizes([4, 4], 4, 9) == [4, 4]
    assert window_sizes([2, 2, 1, 4], 5, 10) == [5, 3, 1, 4]


# ------------------------------------------------------------------------------------------------ projection


def test_projection_is_the_pass_ratio_when_passes_cost_the_same() -> None:
    records = [
        {"label": "AR", "method": "autoregressive", "pass_windows": {"1": 20.0}},
        {"label": "J", "method": "jacobi", "pass_windows": {"20": 1.0, "10": 2.0, "2": 2.0}},
    ]
    flat = {1: 1.0, 128: 1.0}
    assert projected_speedups(records, flat) == {"AR": 1.0, "J": pytest.approx(4.0)}
    linear = {1: 1.0, 128: 128.0}  # cost grows with every token: wide passes are no cheaper
    assert chunk_cost(records[1]["pass_windows"], linear) == pytest.approx(44.0)
    assert projected_speedups(records, linear)["J"] == pytest.approx(20 / 44)
    assert interpolate({1: 1.0, 3: 3.0}, 2) == pytest.approx(2.0)
    with pytest.raises(ValueError, match="hold no AR record"):
        projected_speedups(records[1:], flat)


def test_roofline_is_memory_bound_for_small_blocks_and_compute_bound_for_large() -> None:
    roof = Roofline()
    assert roof.seconds(1) == pytest.approx(roof.seconds(16))
    assert roof.seconds(4096) > 2 * roof.seconds(1)


def test_pass_cost_measures_every_block_on_a_warm_cache() -> None:
    m = model("llama")
    prefix = inputs(m, seed=0)["input_ids"]

    def forward(ids, cache):
        return m(input_ids=ids, use_cache=True, **{cache_key({}): cache})

    cost = pass_cost(forward, prefix, m.config.vocab_size, blocks=(1, 8), repeats=1, progress=False)
    assert set(cost) == {1, 8} and all(v > 0 for v in cost.values())


# ------------------------------------------------------------------------------------------------ decoders


def test_decoders_select_themselves_through_generate_keywords() -> None:
    ids = torch.arange(5)
    warm = torch.tensor([[1, 2, 3]])
    assert Greedy().kwargs(Context(ids)) == {}
    assert Jacobi(7, "warm_start").kwargs(Context(ids, {"warm_start": warm}))["init"] is warm
    assert Jacobi(7, "warm_start").kwargs(Context(ids))["init"] == "random"  # first call of an episode
    assert PromptLookup(5).kwargs(Context(ids))["prompt_lookup_num_tokens"] == 5
    with pytest.raises(ValueError, match="unknown Jacobi init"):
        Jacobi(7, "zeros")
    with pytest.raises(ValueError, match="horizon must be >= 1"):
        Jacobi(0)


def test_shifted_chunk_keeps_the_plan_and_holds_or_extrapolates() -> None:
    previous = np.array([[[0.0, 1.0], [0.1, 1.0], [0.2, 0.8]]])  # [B=1, m=3, D=2]
    held = shifted_chunk(previous, executed=1)
    assert np.allclose(held, [[[0.1, 1.0], [0.2, 0.8], [0.2, 0.8]]])
    moving = shifted_chunk(previous, executed=3, extrapolate=True)
    assert np.allclose(moving, [[[0.3, 0.6], [0.4, 0.4], [0.5, 0.2]]])
    with pytest.raises(ValueError, match="executed must be within"):
        shifted_chunk(previous, executed=4)


def test_warm_starts_shift_the_previous_chunk(trained_policy) -> None:
    fmt = trained_policy.chunk_format
    first = int(trained_policy.action_tokenizer.first_action_id)
    body = first + 40 + 8 * np.arange(fmt.n_action_tokens).reshape(fmt.chunk_size, fmt.action_dim) % 150
    previous = [*body.reshape(-1).tolist(), fmt.end_token_id]
    guesses = warm_starts(trained_policy, previous, executed=2)
    held = guesses["warm_start"][0]
    assert held[-1] == fmt.end_token_id
    rows = held[:-1].reshape(fmt.chunk_size, fmt.action_dim).numpy()
    expected = trained_policy.encode_actions(trained_policy.decode_tokens(np.asarray([previous]))[0][0])
    assert (rows[:3] == expected[2:]).all() and (rows[3:] == expected[-1]).all()
    moving = guesses["warm_start_extrapolate"][0][:-1].reshape(fmt.chunk_size, fmt.action_dim).numpy()
    assert (moving[:3] == rows[:3]).all() and not (moving[3:] == rows[3:]).all()
    assert warm_starts(trained_policy, previous[:3], executed=2) == {}  # a malformed chunk gives no guess


def test_benchmark_on_a_trained_vla_checks_exactness_and_can_fail(trained_policy, tmp_path) -> None:
    obs = _observations(trained_policy)
    l = trained_policy.chunk_format.n_action_tokens + 1  # noqa: E741 - the paper's name
    pool = NgramPool()
    decoders = [Jacobi(4, "random"), Jacobi(l, "warm_start"), Jacobi(l, "random", refine=pool, refine_name="ngram"),
                PromptLookup(5), Assisted(trained_policy.model, "self")]  # fmt: skip
    results = run(trained_policy, obs, decoders, repeats=1, warmup=0, progress=False)
    records = {r["label"]: r for r in summarise(results, executed=5, repeats=1)}
    assert all(t.target_passes == len(t.tokens) - 1 for t in results.trials["AR"])  # one pass per token
    ar_passes = records["AR"]["forward_passes_per_chunk"]
    jacobi = records[f"Jacobi n={l} warm_start"]
    assert jacobi["exact"] and jacobi["forward_passes_per_chunk"] < ar_passes  # a trained model converges early
    assert records[f"Jacobi n={l} random + ngram"]["exact"] and pool.table  # the pool saw the chunks
    assert records["assisted (self)"]["exact"]  # the target as its own draft accepts every proposal
    assert records["assisted (self)"]["draft_forward_passes_per_chunk"] > 0
    assert sum(jacobi["pass_windows"].values()) == pytest.approx(jacobi["forward_passes_per_chunk"])

    # negative control: corrupt one token of one Jacobi trial and the record says so
    results.trials["Jacobi n=4 random"][1].tokens[3] += 1
    broken = {r["label"]: r for r in summarise(results, executed=5, repeats=1)}["Jacobi n=4 random"]
    assert not broken["exact"] and broken["exact_fraction"] == pytest.approx(0.75)

    out = tmp_path / "speed.json"
    out.write_text(json.dumps({"runs": [{"policy": "pi0_fast", "method": "jacobi"}]}))
    report = {"machine": {}, "model": {}, "runs": list(records.values())}
    paths = write_report(report, out)
    saved = json.loads(out.read_text())["runs"]
    assert [r["policy"] for r in saved].count("pi0_fast") == 1  # other policies' records are kept
    for key in ("method", "horizon", "init", "tokens_per_s", "forward_passes_per_chunk", "iterations",
                "fixed_tokens", "ms_per_chunk", "hz", "exact", "model_variant"):  # fmt: skip
        assert all(key in r for r in saved if r["policy"] != "pi0_fast")
    assert all(p.exists() and p.stat().st_size > 0 for p in paths)
    assert {p.suffix for p in paths} == {".json", ".md", ".png"}
    distilled = [{**r, "model_variant": "distilled"} for r in records.values()]
    write_report({"machine": {}, "model": {}, "runs": distilled}, out, "distilled")
    write_report({"machine": {}, "model": {}, "runs": list(records.values())}, out)  # base again: replaced
    saved = json.loads(out.read_text())["runs"]
    variants = [r.get("model_variant") for r in saved if r["policy"] != "pi0_fast"]
    assert variants.count("base") == variants.count("distilled") == len(records)
    assert "model_variant = distilled" in out.with_suffix(".md").read_text()
    assert (tmp_path / "speed_distilled_horizon.png").exists()


def test_results_are_written_readable_by_others(tmp_path):
    """Atomic writes go through mkstemp (0600); the renamed file gets the mode a plain open would give it."""
    import os
    import stat

    from pdvla_generate.io import atomic_write_json

    old = os.umask(0o022)
    try:
        path = atomic_write_json(tmp_path / "result.json", {"ok": True})
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == 0o644
    assert not list(tmp_path.glob(".result.json.*")), "no temporary file is left behind"
