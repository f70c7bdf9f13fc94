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
from pdvla_generate.sim.evaluate import Setting, configure, evaluate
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
                Setting("jacobi", 21, "head", 2, refine="ngram"), Setting("jacobi", 21, "head", 2, refine="recycle"),
                Setting("jacobi", 21, "head_warm_start", 2)]  # fmt: skip
    records = evaluate(policy, lambda: make_so101_env(32, max_steps=8), "so101", settings, [0, 1], progress=False)
    assert [r["same_actions_as_ar"] for r in records] == [None, True, True, True, True]
    assert [r["init"] for r in records[1:]] == ["head", "head", "head", "head_warm_start"]
    assert [r["refine"] for r in records[1:]] == ["none", "ngram", "recycle", "none"]


def test_settings_compare_heads_in_one_run(with_head: Path, tmp_path: Path) -> None:
    """``Setting.guess_head``: another head for one setting, the policy's own back for the next."""
    import torch

    from pdvla_generate.guess_head import GuessHead

    policy = PDVLAPolicy.from_pretrained(str(with_head))
    own = policy.vla.guess_head
    torch.manual_seed(1)
    GuessHead(own.config).save(tmp_path / "untrained")  # same shape, other weights
    settings = [Setting("autoregressive", chunk_size=2), Setting("jacobi", 21, "head", 2),
                Setting("jacobi", 21, "head", 2, guess_head=str(tmp_path / "untrained"))]  # fmt: skip
    records = evaluate(policy, lambda: make_so101_env(32, max_steps=8), "so101", settings, [0], progress=False)
    assert [r["same_actions_as_ar"] for r in records] == [None, True, True]
    assert records[2]["setting"] == "Jacobi h21 head [untrained] c2" and records[2]["guess_head"].endswith("untrained")
    assert policy.vla.guess_head is not own  # the last setting's head is attached now ...
    configure(policy, settings[1])
    assert policy.vla.guess_head is own  # ... and a setting without one gets the policy's own back
    with pytest.raises(ValueError, match="guess_head is read by init head"):
        Setting("jacobi", 21, "random", 2, guess_head=str(tmp_path / "untrained"))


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


@pytest.mark.parametrize("name", ["so101_pdvla_dagger", "aloha_pdvla"])
def test_shipped_head_fits_its_policy(name: str) -> None:
    from pdvla_generate.policies import checkpoint_path

    folder = checkpoint_path(name)
    policy = PDVLAPolicy.from_pretrained(str(folder))
    head = policy.vla.guess_head
    assert head is not None and head.matches(policy.vla.model)  # trained on exactly these weights
    assert head.config.training["held_out"]["token_accuracy"] > 0.5
    assert sum(p.stat().st_size for p in folder.iterdir()) < 5_000_000  # the package's budget per checkpoint


def test_train_guess_refuses_an_unknown_kind_before_decoding(so101_checkpoint: Path, so101_dataset: Path) -> None:
    with pytest.raises(SystemExit, match="--kinds 'lstm'"):
        main(["sim", "train-guess", "--policy", str(so101_checkpoint), "--dataset", str(so101_dataset),
              "--kinds", "lstm"])  # fmt: skip


def test_rollout_targets_are_the_policy_own_greedy_chunks(so101_checkpoint: Path) -> None:
    """``--rollouts``: every chunk the policy decodes in closed loop is a target, and each is greedy's chunk
    with the prefill's hidden state of that observation (checked on each episode's first observation)."""
    import torch

    from pdvla_generate.guesses import prefill_hidden
    from pdvla_generate.sim.evaluate import configure, policy_batch
    from pdvla_generate.sim.guess_rollouts import rollout_targets

    policy = PDVLAPolicy.from_pretrained(str(so101_checkpoint))
    policy.config.n_action_steps = 2
    targets = rollout_targets(policy, lambda: make_so101_env(32, max_steps=8), [0, 1], progress=False)
    assert targets.group.tolist() == [0] * 4 + [1] * 4  # 8 steps, 2 executed per chunk
    assert targets.tokens.shape == (8, 21) and targets.hidden.shape[0] == 8
    reference = PDVLAPolicy.from_pretrained(str(so101_checkpoint))
    configure(reference, Setting("autoregressive", chunk_size=2))
    reference.call_log = []
    env = make_so101_env(32, max_steps=8)
    try:
        for seed in (0, 1):
            obs, _ = env.reset(seed=seed)
            with torch.no_grad(), prefill_hidden(reference.model, True) as caught:
                reference.predict_action_chunk(policy_batch(obs, env.task_description))
            row = int((targets.group == seed).nonzero()[0])
            assert reference.call_log[-1]["token_ids"].tolist() == [targets.tokens[row].tolist()]
            torch.testing.assert_close(caught.hidden, targets.hidden[row : row + 1])
    finally:
        env.close()
    assert not torch.equal(targets.hidden[0], targets.hidden[4])  # the two seeds' observations differ


def test_train_guess_from_rollouts(so101_checkpoint: Path, tmp_path: Path) -> None:
    folder = tmp_path / "policy"
    shutil.copytree(so101_checkpoint, folder)
    args = ["sim", "train-guess", "--policy", str(folder), "--rollouts", "2", "--first-seed", "0", "--kinds", "linear",
            "--steps", "10", "--first-token", "--ordinal", "1.5", "--work-dir", str(tmp_path / "work")]  # fmt: skip
    assert main(args) == 0
    report = json.loads((tmp_path / "work" / "guess_head_kinds.json").read_text())
    assert report["datasets"] == ["so101 rollouts, seeds 0-1"]
    head = PDVLAPolicy.from_pretrained(str(folder)).vla.guess_head
    assert head.config.first_token and head.config.training["ordinal"] == 1.5
    with pytest.raises(SystemExit, match="needs observations"):
        main(["sim", "train-guess", "--policy", str(folder)])


def test_recycle_pools_every_pass(so101_checkpoint: Path) -> None:
    """``refine="recycle"`` (rejection recycling) keeps each pass's outputs too: its pool outgrows ``ngram``'s."""
    from pdvla_generate.sim.evaluate import rollout

    sizes = {}
    for refine in ("ngram", "recycle"):
        policy = PDVLAPolicy.from_pretrained(str(so101_checkpoint))
        policy.config.decoding, policy.config.init, policy.config.refine = "jacobi", "random", refine
        env = make_so101_env(32, max_steps=6)
        try:
            rollout(policy, env, 0)
        finally:
            env.close()
        assert policy.ngram_pool.trajectories == (refine == "recycle")
        sizes[refine] = len(policy.ngram_pool.table)
    assert sizes["recycle"] > sizes["ngram"]
