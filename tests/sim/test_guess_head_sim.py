"""The guess head through the robot stack: ``pdvla sim train-guess`` on a recorded dataset, the head saved
beside a LeRobot checkpoint and loaded with it, closed-loop episodes and ``pdvla bench`` with it giving
AR's actions, and a config that asks for a head it does not have failing clearly."""

import json
import shutil
from pathlib import Path

import pytest

from pdvla_generate.cli import main
from pdvla_generate.guess_head import CONFIG_NAME, WEIGHTS_NAME, GuessHeadError
from pdvla_generate.lerobot.modeling_pdvla import PDVLAPolicy
from pdvla_generate.sim.evaluate import Setting, evaluate
from pdvla_generate.sim.so101 import make_so101_env


@pytest.fixture(scope="module")
def with_head(so101_checkpoint: Path, so101_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("with_head") / "policy"
    shutil.copytree(so101_checkpoint, folder)
    work = folder.parent / "work"
    args = ["sim", "train-guess", "--policy", str(folder), "--dataset", str(so101_dataset), "--kinds",
            "linear,mlp", "--steps", "40", "--width", "64", "--work-dir", str(work)]  # fmt: skip
    assert main(args) == 0
    return folder


def test_train_guess_saves_the_head_beside_the_policy(with_head: Path) -> None:
    assert (with_head / CONFIG_NAME).exists() and (with_head / WEIGHTS_NAME).exists()
    report = json.loads((with_head.parent / "work" / "guess_head_kinds.json").read_text())
    assert [r["kind"] for r in report["kinds"]] == ["linear", "mlp"] and report["chosen"] in ("linear", "mlp")
    assert all(0 <= r["held_out_token_accuracy"] <= 1 for r in report["kinds"])
    policy = PDVLAPolicy.from_pretrained(str(with_head))
    assert policy.vla.guess_head is not None and policy.vla.guess_head.config.kind == report["chosen"]
    policy.save_pretrained(with_head.parent / "saved")  # LeRobot's save keeps the head beside the weights
    assert (with_head.parent / "saved" / WEIGHTS_NAME).exists()


def test_closed_loop_with_the_head_gives_ar_actions(with_head: Path) -> None:
    policy = PDVLAPolicy.from_pretrained(str(with_head))
    settings = [Setting("autoregressive", chunk_size=2), Setting("jacobi", 21, "head", 2),
                Setting("jacobi", 21, "head", 2, refine="ngram"),
                Setting("jacobi", 21, "head_warm_start", 2)]  # fmt: skip
    records = evaluate(policy, lambda: make_so101_env(32, max_steps=8), "so101", settings, [0, 1], progress=False)
    assert [r["same_actions_as_ar"] for r in records] == [None, True, True, True]
    assert [r["init"] for r in records[1:]] == ["head", "head", "head_warm_start"]


def test_bench_with_the_head(with_head: Path, so101_dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "head.json"
    args = ["bench", "--policy", str(with_head), "--dataset", str(so101_dataset), "--no-draft", "--horizons", "l",
            "--inits", "random", "--variants", "head,head+ngram,head_warm_start", "--executed", "3",
            "--prompt-lookup", "0", "--episodes", "1", "--per-episode", "3", "--repeats", "1", "--out", str(out),
            "--no-progress"]  # fmt: skip
    assert main(args) == 0
    runs = {r["label"]: r for r in json.loads(out.read_text())["runs"]}
    assert {"Jacobi n=21 head", "Jacobi n=21 head + ngram", "Jacobi n=21 head_warm_start"} <= set(runs)
    assert all(r["exact"] for r in runs.values())


def test_a_config_asking_for_a_missing_head_fails_clearly(so101_checkpoint: Path, tmp_path: Path) -> None:
    folder = tmp_path / "policy"
    shutil.copytree(so101_checkpoint, folder)
    config = json.loads((folder / "config.json").read_text())
    (folder / "config.json").write_text(json.dumps({**config, "init": "head"}))
    with pytest.raises(GuessHeadError, match="no guess head: train one"):
        PDVLAPolicy.from_pretrained(str(folder))


def test_shipped_head_fits_its_policy() -> None:
    from pdvla_generate.policies import checkpoint_path

    folder = checkpoint_path("so101_pdvla_dagger")
    policy = PDVLAPolicy.from_pretrained(str(folder))
    head = policy.vla.guess_head
    assert head is not None and head.matches(policy.vla.model)  # trained on exactly these weights
    assert head.config.training["held_out"]["token_accuracy"] > 0.5
    assert sum(p.stat().st_size for p in folder.iterdir()) < 5_000_000  # the package's budget per checkpoint


def test_train_guess_refuses_an_unknown_kind_before_decoding(so101_checkpoint: Path, so101_dataset: Path) -> None:
    with pytest.raises(SystemExit, match="--kinds 'lstm'"):
        main(["sim", "train-guess", "--policy", str(so101_checkpoint), "--dataset", str(so101_dataset),
              "--kinds", "lstm"])  # fmt: skip
