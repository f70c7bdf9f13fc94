"""CI smoke of ``pdvla bench`` and ``pdvla bench scaling`` on a real recorded dataset and a trained
checkpoint: every decoder runs, the files of the contract are written, and Jacobi equals AR."""

import json
from pathlib import Path

import numpy as np
import pytest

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
            "--seven-b-layers", "1", "--blocks", "1,2", "--rounds", "1", "--repeats", "1",
            "--vla-batches", "2", "--curve-batches", "1,2"]  # fmt: skip
    subprocess.run(args, cwd=root, env=env, check=True, timeout=600)
    text = (tmp_path / "gpu_cpu.json").read_text()
    report = json.loads(text)
    assert report["device"] == "cpu" and report["device_name"] == "cpu"
    (record,) = report["vla"]
    assert record["dtype"] == "float32" and record["tokens_per_chunk"] == 21 and record["batch_size"] == 2
    assert set(record["runs"]) == {"AR", "Jacobi h=1", "Jacobi h=21", "AR compiled", "Jacobi h=1 compiled",
                                   "Jacobi h=21 compiled"}  # fmt: skip
    assert all(run["same_tokens_as_ar"] for run in record["runs"].values())
    assert record["runs"]["Jacobi h=21 compiled"]["passes"] < 20 == record["runs"]["AR compiled"]["passes"]
    assert [c["batch_size"] for c in report["pass_cost"]] == [1, 2]
    assert all(set(curve["seconds"]) == {"1", "2"} for curve in report["pass_cost"])
    assert str(root) not in text and str(tmp_path) not in text  # no absolute path of this machine
    assert (tmp_path / "gpu_cpu.md").read_text().startswith("# `pdvla bench gpu`")


def test_bench_batches_records_every_decoder_per_batch_size(
    so101_dataset: Path, so101_checkpoint: Path, tmp_path: Path
) -> None:
    """``pdvla bench batches``: AR, joint, row by row and auto at each batch size, all with AR's tokens."""
    out = tmp_path / "batches.json"
    args = ["bench", "batches", "--policy", str(so101_checkpoint), "--dataset", str(so101_dataset),
            "--batches", "1,3", "--calls", "1", "--learn", "2", "--auto-warmup", "1", "--episodes", "1",
            "--per-episode", "4", "--out", str(out), "--no-progress"]  # fmt: skip
    assert main(args) == 0
    report = json.loads(out.read_text())
    records = {(r["batch_size"], r["decoder"]): r for r in report["records"]}
    assert set(records) == {(b, d) for b in (1, 3) for d in ("ar", "jacobi_joint", "jacobi_rows", "jacobi_auto")}
    assert all(r["same_tokens_as_ar"] for r in records.values())
    assert records[(3, "ar")]["passes_per_call"] == 20 and records[(3, "jacobi_rows")]["passes_per_call"] < 20
    assert "machine" in report and out.with_suffix(".png").stat().st_size > 0
    assert "| 3 | jacobi_auto |" in out.with_suffix(".md").read_text()


def test_bench_batches_compiled_decoders_have_ar_tokens(
    so101_dataset: Path, so101_checkpoint: Path, tmp_path: Path
) -> None:
    """``pdvla bench batches --compiled`` (inductor, as users run it): compiled AR and Jacobi's compiled path
    jointly, row by row and with "auto" at a batch of 2, every chunk equal to AR's; the pass costs recorded."""
    out = tmp_path / "batches.json"
    args = ["bench", "batches", "--policy", str(so101_checkpoint), "--dataset", str(so101_dataset),
            "--batches", "2", "--calls", "1", "--learn", "1", "--auto-warmup", "1", "--episodes", "1",
            "--per-episode", "4", "--compiled", "--out", str(out), "--no-progress"]  # fmt: skip
    assert main(args) == 0
    report = json.loads(out.read_text())
    records = {r["decoder"]: r for r in report["records"]}
    compiled = {"ar_compiled", "jacobi_joint_compiled", "jacobi_rows_compiled", "jacobi_auto_compiled"}
    assert compiled <= set(records) and all(r["same_tokens_as_ar"] for r in records.values())
    assert records["jacobi_rows_compiled"]["passes_per_call"] < records["ar_compiled"]["passes_per_call"] == 20
    assert {(c["rows"], c["path"]) for c in report["pass_costs"]} >= {(1, "compiled"), (2, "compiled")}


def test_bench_eval_runs_lerobot_eval_batches(so101_checkpoint: Path, tmp_path: Path) -> None:
    """``pdvla bench eval``: lerobot-eval's eval_policy over vectorised envs, every setting with AR's actions."""
    out = tmp_path / "eval.json"
    args = ["bench", "eval", "--policy", str(so101_checkpoint), "--batches", "2", "--repeats", "1",
            "--episode-length", "6", "--image-size", "32", "--out", str(out), "--no-progress"]  # fmt: skip
    assert main(args) == 0
    records = json.loads(out.read_text())["records"]
    assert {r["setting"] for r in records} == {"ar", "jacobi_joint", "jacobi_rows", "jacobi_auto"}
    assert all(r["same_actions_as_ar"] and r["batch_size"] == 2 and r["episodes"] == 2 for r in records)
    assert all(r["calls_per_eval"] >= 2 for r in records)


def test_export_arrays_replays_the_same_observations(so101_dataset: Path, tmp_path: Path) -> None:
    """``pdvla sim export-arrays``: the dataset as one .npz, which train_vla reads and ``pdvla bench --dataset``
    replays with the same frames as the LeRobotDataset (so both run on a transformers LeRobot does not pin)."""
    from pdvla_generate.bench.replay import replay_observations
    from pdvla_generate.sim.cli import main as sim_main
    from pdvla_generate.sim.episodes import ENV_STATE, STATE
    from pdvla_generate.vla.train_vla import samples_from_arrays

    out = tmp_path / "frames.npz"
    sim_main(["export-arrays", "--dataset", str(so101_dataset), "--out", str(out)])
    assert [p.name for p in tmp_path.iterdir()] == ["frames.npz"]  # written atomically, no temp file left
    data = np.load(out, allow_pickle=False)
    assert data["images"].dtype == np.uint8 and data["actions"].shape[1:] == (5, 4)
    assert len(samples_from_arrays(data["images"], list(data["instructions"]), data["states"], data["actions"])) > 0
    from_npz = replay_observations(out, 5, [], [], episodes=2, per_episode=3, every=5)
    from_lerobot = replay_observations(so101_dataset, 5, [STATE, ENV_STATE], ["observation.images.front"], 2, 3, 5)
    assert len(from_npz) == len(from_lerobot) > 2
    for a, b in zip(from_npz, from_lerobot, strict=True):
        assert (a.episode, a.frame, a.instruction) == (b.episode, b.frame, b.instruction)
        np.testing.assert_array_equal(a.state, b.state)
        np.testing.assert_array_equal(np.stack(a.images), np.stack(b.images))
    np.savez(tmp_path / "bad.npz", images=data["images"][:2])
    with pytest.raises(SystemExit, match="lacks .*episode_index"):
        replay_observations(tmp_path / "bad.npz", 5, [], [], 1, 1, 5)


def test_bench_precision_checks_each_chunk_against_its_reference(tmp_path: Path) -> None:
    """``pdvla bench precision`` on one SO-101 episode of the shipped policy: float32 Jacobi re-decoded by float32
    AR on every observation it queried flips no chunk (the exactness promise, in closed loop); bf16 AR is checked
    against float32 AR on the same observations; the records, table and plot are written."""
    args = ["bench", "precision", "--env", "so101", "--episodes", "1", "--arms", "fp32-jacobi,bf16-ar-f32head",
            "--out", str(tmp_path)]  # fmt: skip
    main(args)
    report = json.loads((tmp_path / "precision_so101.json").read_text())
    arms = {a["arm"]: a for a in report["arms"]}
    assert report["complete"] and set(arms) == {"fp32-jacobi", "bf16-ar-f32head"}
    exact, bf16 = arms["fp32-jacobi"], arms["bf16-ar-f32head"]
    assert exact["reference"] == "fp32-ar" and bf16["reference"] == "fp32-ar" and bf16["float32_logits"]
    assert exact["compared_chunks"] == exact["chunks"] > 0 and exact["flipped_chunks"] == 0
    assert bf16["compared_chunks"] == bf16["chunks"] > 0 and 0 <= bf16["flipped_chunks"] <= bf16["compared_chunks"]
    assert exact["forward_passes_per_chunk"] < 20 and bf16["forward_passes_per_chunk"] == 20
    assert "flip rate" in (tmp_path / "precision_so101.md").read_text()
    assert (tmp_path / "precision_so101.png").stat().st_size > 0
