"""CI smoke of ``pdvla bench`` and ``pdvla bench scaling`` on a real recorded dataset and a trained
checkpoint: every decoder runs, the files of the contract are written, and Jacobi equals AR."""

import json
from pathlib import Path

from pdvla_generate.cli import main


def test_bench_command_writes_the_contract(so101_dataset: Path, so101_checkpoint: Path, tmp_path: Path) -> None:
    out = tmp_path / "decoding_speed.json"
    args = ["bench", "--policy", str(so101_checkpoint), "--dataset", str(so101_dataset), "--draft",
            str(so101_checkpoint), "--horizons", "D,l", "--episodes", "1", "--per-episode", "2", "--repeats", "1",
            "--out", str(out), "--no-progress"]  # fmt: skip
    assert main(args) == 0
    report = json.loads(out.read_text())
    runs = {r["label"]: r for r in report["runs"]}
    assert {r["method"] for r in runs.values()} == {"autoregressive", "jacobi", "prompt_lookup", "assisted"}
    assert all(r["exact"] for r in runs.values() if r["method"] in ("jacobi", "assisted"))
    assert report["dataset"]["observations"] == 2 and "machine" in report
    for suffix in ("_horizon.png", "_speed.png"):
        assert (tmp_path / f"decoding_speed{suffix}").stat().st_size > 0

    cost = tmp_path / "pass_cost.json"
    args = ["bench", "scaling", "--policy", str(so101_checkpoint), "--blocks", "1,4,32", "--repeats", "1",
            "--skip-7b", "--speed", str(out), "--out", str(cost), "--no-progress"]  # fmt: skip
    assert main(args) == 0
    scaling = json.loads(cost.read_text())
    assert set(scaling["projection"]["small_vla_cpu"]) == {r["label"] for r in runs.values() if r["horizon"] or
                                                           r["method"] == "autoregressive"}  # fmt: skip
    assert cost.with_suffix(".png").stat().st_size > 0
