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


def test_bench_compiled_adds_compiled_ar_and_compiled_jacobi(
    so101_dataset: Path, so101_checkpoint: Path, tmp_path: Path
) -> None:
    """``--compiled``: transformers' static-cache compiled AR and Jacobi's compiled path, interleaved, exact."""
    out = tmp_path / "compiled.json"
    args = ["bench", "--policy", str(so101_checkpoint), "--dataset", str(so101_dataset), "--no-draft",
            "--horizons", "l", "--inits", "random", "--variants", "warm_start+ngram", "--prompt-lookup", "0",
            "--compiled", "--episodes", "1", "--per-episode", "2", "--repeats", "1", "--out", str(out),
            "--no-progress"]  # fmt: skip
    assert main(args) == 0
    runs = {r["label"]: r for r in json.loads(out.read_text())["runs"]}
    assert set(runs) == {"AR", "AR compiled", "Jacobi n=21 random", "Jacobi n=21 warm_start + ngram",
                         "Jacobi n=21 random compiled", "Jacobi n=21 warm_start + ngram compiled"}  # fmt: skip
    assert all(r["exact"] for r in runs.values())
    assert runs["AR compiled"]["compiled"] and runs["AR compiled"]["forward_passes_per_chunk"] == 20
    fast = runs["Jacobi n=21 random compiled"]
    assert fast["forward_passes_per_chunk"] == runs["Jacobi n=21 random"]["forward_passes_per_chunk"] < 20
    assert fast["speedup_vs_compiled_ar"] > 0 and fast["first_call_s"] > 0
    assert "vs AR compiled" in out.with_suffix(".md").read_text()


def test_gpu_script_runs_on_a_cpu(tmp_path: Path) -> None:
    """``benchmarks/gpu.sh cpu``: the one-shot GPU script, kept ready and tested here on a CPU."""
    import os
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "OUT": str(tmp_path), "PYTHON": sys.executable}
    args = ["bash", "benchmarks/gpu.sh", "cpu", "--dtypes", "float32", "--policies", "so101_pdvla",
            "--seven-b-layers", "1", "--blocks", "1,2", "--rounds", "1", "--repeats", "1"]  # fmt: skip
    subprocess.run(args, cwd=root, env=env, check=True, timeout=600)
    text = (tmp_path / "gpu_cpu.json").read_text()
    report = json.loads(text)
    assert report["device"] == "cpu" and report["device_name"] == "cpu"
    (record,) = report["vla"]
    assert record["dtype"] == "float32" and record["tokens_per_chunk"] == 21
    assert set(record["runs"]) == {"AR", "Jacobi h=1", "Jacobi h=21", "AR compiled", "Jacobi h=1 compiled",
                                   "Jacobi h=21 compiled"}  # fmt: skip
    assert all(run["same_tokens_as_ar"] for run in record["runs"].values())
    assert record["runs"]["Jacobi h=21 compiled"]["passes"] < 20 == record["runs"]["AR compiled"]["passes"]
    assert set(report["pass_cost"][0]["seconds"]) == {"1", "2"}
    assert str(root) not in text and str(tmp_path) not in text  # no absolute path of this machine
    assert (tmp_path / "gpu_cpu.md").read_text().startswith("# `pdvla bench gpu`")
