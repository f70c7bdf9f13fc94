"""The README's headline figure: which records it shows, and that it is written."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from pdvla_generate.bench.headline import plot_headline, select_headline_runs, setting_label, write_headline

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results"


def record(env: str, run_id: str | None, decoding: str, hz: float, passes: float, **kw: Any) -> dict[str, Any]:
    base = {
        "env": env,
        "run_id": run_id,
        "policy": f"checkpoints/{env}_policy",
        "decoding": decoding,
        "horizon": None if decoding == "autoregressive" else 21,
        "init": None if decoding == "autoregressive" else "random",
        "refine": "none",
        "chunk_size": 5,
        "temporal_ensemble": None,
        "episodes": 50,
        "success_rate": 0.5,
        "same_actions_as_ar": None if decoding == "autoregressive" else True,
        "hz": hz,
        "forward_passes_per_chunk": passes,
    }
    return {**base, **kw}


def synthetic() -> list[dict[str, Any]]:
    return [
        # no run_id: never shown, even though it is the fastest
        record("so101", None, "autoregressive", 500.0, 20.0),
        record("so101", None, "jacobi", 900.0, 5.0),
        # run A: AR, the paper's setting at two horizons, and a faster warm start + n-gram
        record("so101", "A", "autoregressive", 90.0, 20.0),
        record("so101", "A", "jacobi", 100.0, 13.0, horizon=4),
        record("so101", "A", "jacobi", 120.0, 9.0),
        record("so101", "A", "jacobi", 140.0, 7.5, init="warm_start", refine="ngram"),
        # run B: more records but no random-init setting, so it does not qualify
        *[record("so101", "B", "jacobi", 150.0 + i, 6.0, init="warm_start") for i in range(5)],
        record("so101", "B", "autoregressive", 80.0, 20.0),
        # aloha: the paper's setting is the best one
        record("aloha", "C", "autoregressive", 30.0, 70.0, horizon=None),
        record("aloha", "C", "jacobi", 57.0, 16.7, horizon=71),
    ]


def test_selects_one_run_per_env_with_ar_paper_and_best() -> None:
    runs = select_headline_runs(synthetic())
    assert [(r.env, r.run_id) for r in runs] == [("so101", "A"), ("aloha", "C")]
    so101, aloha = runs
    assert so101.ar["hz"] == 90.0
    assert so101.paper["horizon"] == 21 and so101.paper["init"] == "random"  # the whole chunk, not h4
    assert so101.best["init"] == "warm_start" and so101.best["hz"] == 140.0
    assert aloha.best == aloha.paper


def test_run_ids_pick_a_run_and_a_missing_one_raises() -> None:
    records = synthetic() + [
        record("so101", "D", "autoregressive", 70.0, 20.0),
        record("so101", "D", "jacobi", 71.0, 19.0),
    ]
    assert select_headline_runs(records, {"so101": "D"})[0].run_id == "D"
    with pytest.raises(ValueError, match="so101"):
        select_headline_runs(records, {"so101": "B"})  # B has no paper setting


def test_labels() -> None:
    assert setting_label(record("so101", "A", "autoregressive", 1.0, 1.0)) == "AR"
    label = setting_label(record("so101", "A", "jacobi", 1.0, 1.0, init="warm_start", refine="ngram"))
    assert label == "Jacobi h21\nwarm start + n-gram"


def test_plot_writes_a_png(tmp_path: Path) -> None:
    path = plot_headline(select_headline_runs(synthetic()), tmp_path / "headline.png")
    assert path.read_bytes().startswith(b"\x89PNG") and path.stat().st_size > 10_000
    assert [p.name for p in tmp_path.iterdir()] == ["headline.png"]  # no temporary file left behind
    with pytest.raises(ValueError):
        plot_headline([], tmp_path / "empty.png")


def test_shipped_records_give_the_readme_runs(tmp_path: Path) -> None:
    """The README's figure: SO-101's DAgger policy run and ALOHA's whole-chunk run, each with its own AR."""
    runs = select_headline_runs(json.loads((RESULTS / "sim_eval.json").read_text())["runs"])
    assert {r.env: r.run_id for r in runs} == {"so101": "2026-12-12T14:22:25", "aloha": "2026-12-15T21:00:01-core1"}
    for run in runs:
        assert run.best["hz"] > run.paper["hz"] > run.ar["hz"]
        assert run.best["forward_passes_per_chunk"] < run.paper["forward_passes_per_chunk"]
    (tmp_path / "sim_eval.json").write_text((RESULTS / "sim_eval.json").read_text())
    assert write_headline(tmp_path).name == "headline.png"
