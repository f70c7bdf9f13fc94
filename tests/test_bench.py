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
from pdvla_generate.bench.scaling import (
    Roofline,
    chunk_cost,
    interpolate,
    pass_cost,
    projected_speedups,
    window_sizes,
)
from pdvla_generate.bench.vla import Observation, run, summarise, warm_start_guess, write_report
from pdvla_generate.compat import cache_key
from pdvla_generate.vla import VLAConfig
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
    with pytest.raises(ValueError, match="no AR record"):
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
    assert Jacobi(7, "warm_start").kwargs(Context(ids, warm))["init"] is warm
    assert Jacobi(7, "warm_start").kwargs(Context(ids))["init"] == "random"  # first call of an episode
    assert PromptLookup(5).kwargs(Context(ids))["prompt_lookup_num_tokens"] == 5
    with pytest.raises(ValueError, match="unknown Jacobi init"):
        Jacobi(7, "zeros")
    with pytest.raises(ValueError, match="horizon must be >= 1"):
        Jacobi(0)


def test_warm_start_guess_shifts_the_previous_chunk(trained_policy) -> None:
    fmt = trained_policy.chunk_format
    first = int(trained_policy.action_tokenizer.first_action_id)
    previous = [first + i for i in range(fmt.n_action_tokens)] + [fmt.end_token_id]
    guess = warm_start_guess(trained_policy, previous, executed=2)
    body = np.asarray(previous[:-1]).reshape(fmt.chunk_size, fmt.action_dim)
    expected = np.concatenate([body[2:], body[-1:], body[-1:]]).reshape(-1)
    assert guess[0, :-1].tolist() == expected.tolist() and guess[0, -1] == fmt.end_token_id
    assert warm_start_guess(trained_policy, previous[:3], executed=2) is None  # a malformed chunk gives no guess


def test_benchmark_on_a_trained_vla_checks_exactness_and_can_fail(trained_policy, tmp_path) -> None:
    obs = _observations(trained_policy)
    l = trained_policy.chunk_format.n_action_tokens + 1  # noqa: E741 - the paper's name
    decoders = [Jacobi(4, "random"), Jacobi(l, "warm_start"), PromptLookup(5), Assisted(trained_policy.model, "self")]
    results = run(trained_policy, obs, decoders, repeats=1, warmup=0, progress=False)
    records = {r["label"]: r for r in summarise(results, executed=5, repeats=1)}
    assert all(t.target_passes == len(t.tokens) - 1 for t in results.trials["AR"])  # one pass per token
    ar_passes = records["AR"]["forward_passes_per_chunk"]
    jacobi = records[f"Jacobi n={l} warm_start"]
    assert jacobi["exact"] and jacobi["forward_passes_per_chunk"] < ar_passes  # a trained model converges early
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
