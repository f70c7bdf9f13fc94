"""The LeRobot plugin: registration, LeRobot's own train/eval CLIs, a trained checkpoint, and AR == Jacobi
actions in closed loop."""

import importlib.metadata
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.configs import EnvConfig
from lerobot.envs.utils import env_to_policy_features
from lerobot.policies.factory import get_policy_class
from lerobot.utils.import_utils import register_third_party_plugins

import pdvla_generate as pg
from pdvla_generate.lerobot import PDVLAConfig, SO101PDVLAEnv
from pdvla_generate.lerobot.modeling_pdvla import PDVLAPolicy
from pdvla_generate.sim.evaluate import Setting, configure, evaluate, summarize
from pdvla_generate.sim.record import load_lerobot_dataset, samples_from_lerobot
from pdvla_generate.sim.so101 import make_so101_env
from pdvla_generate.vla import VLAPolicy

BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl"}


def test_plugin_registers_through_lerobots_discovery():
    assert importlib.metadata.distribution("lerobot_policy_pdvla")
    register_third_party_plugins()
    assert "pdvla" in PreTrainedConfig.get_known_choices()
    assert get_policy_class("pdvla") is PDVLAPolicy
    assert EnvConfig.get_choice_class("so101_pdvla") is SO101PDVLAEnv


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [({"decoding": "beam"}, "decoding must be one of"), ({"init": "zeros"}, "init must be one of"),
     ({"n_action_steps": 6}, "n_action_steps <= chunk_size"), ({"horizon": 0}, "horizon must be >= 1"),
     ({"state_noise": -0.1}, "state_noise is a standard deviation"), ({"bin_tolerance": -1}, "bin_tolerance"),
     ({"early_exit": 0}, "early_exit"), ({"bin_tolerance": 2, "early_exit": 3}, "choose one approximate rule")],
)  # fmt: skip
def test_bad_config_is_a_clear_error(kwargs, message):
    with pytest.raises(ValueError, match=message):
        PDVLAConfig(**kwargs)


def test_policy_without_statistics_says_how_to_get_them():
    policy_features = env_to_policy_features(SO101PDVLAEnv(image_size=32))
    config = PDVLAConfig(
        input_features={k: f for k, f in policy_features.items() if k != "action"},
        output_features={"action": policy_features["action"]},
    )
    with pytest.raises(ValueError, match="train it on a dataset"):
        PDVLAPolicy(config)


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    done = subprocess.run(args, cwd=cwd, env=ENV, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return done


def test_lerobot_train_then_lerobot_eval(so101_dataset, tmp_path):
    out = tmp_path / "train"
    _run([str(BIN / "lerobot-train"), "--dataset.repo_id=pdvla/test_so101", f"--dataset.root={so101_dataset}",
          "--policy.type=pdvla", "--policy.push_to_hub=false", "--policy.device=cpu", "--policy.text_layers=1",
          "--policy.text_hidden_size=64", "--policy.state_noise=0.05", f"--output_dir={out}", "--steps=2",
          "--batch_size=4", "--env_eval_freq=0", "--save_freq=2", "--log_freq=1", "--num_workers=0",
          "--wandb.enable=false"], tmp_path)  # fmt: skip
    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    assert (checkpoint / "model.safetensors").exists() and (checkpoint / "config.json").exists()
    saved = json.loads((checkpoint / "config.json").read_text())
    assert saved["type"] == "pdvla" and saved["state_noise"] == 0.05
    _run([str(BIN / "lerobot-eval"), f"--policy.path={checkpoint}", "--env.type=so101_pdvla", "--env.image_size=32",
          "--env.episode_length=6", "--eval.n_episodes=1", "--eval.batch_size=1", "--policy.device=cpu",
          f"--output_dir={tmp_path / 'eval'}"], tmp_path)  # fmt: skip
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1 and info["overall"]["pc_success"] == 0.0
    _run([str(BIN / "lerobot-eval"), f"--policy.path={checkpoint}", "--env.type=so101_pdvla", "--env.image_size=32",
          "--env.episode_length=6", "--eval.n_episodes=2", "--eval.batch_size=2", "--policy.device=cpu",
          "--policy.horizon_auto=true", f"--output_dir={tmp_path / 'eval_batch'}"], tmp_path)  # fmt: skip
    batched = json.loads((tmp_path / "eval_batch" / "eval_info.json").read_text())
    assert batched["overall"]["n_episodes"] == 2  # two vectorised envs, the batch decoded with horizon="auto"


def _observation(dataset, index: int) -> dict:
    item = dataset[index]
    batch = {k: v[None] for k, v in item.items() if k.startswith("observation.")}
    batch["task"] = [item["task"]]
    return batch


def test_trained_checkpoint_loads_and_decodes_the_same_chunk_both_ways(so101_checkpoint, so101_dataset):
    policy = PDVLAPolicy.from_pretrained(str(so101_checkpoint))
    dataset = load_lerobot_dataset(so101_dataset)
    chunks = {}
    for setting in (Setting("autoregressive"), Setting("jacobi"), Setting("jacobi", 4, "pad")):
        configure(policy, setting)
        chunks[setting.label] = [policy.predict_action_chunk(_observation(dataset, i)) for i in (0, 20, 40)]
    reference = chunks.pop("AR")
    for label, got in chunks.items():
        assert all(torch.equal(a, b) for a, b in zip(reference, got, strict=True)), label
    assert reference[0].shape == (1, 5, 4)
    last = policy.decode_log[-1]  # Jacobi h4 from pad guesses reports its own passes: 1..20 after the prefill
    assert 1 <= last["forward_passes"] <= 20 and last["forward_passes"] == sum(last["iterations"])
    blocks = -(-(last["new_tokens"] - 1) // 4)  # the prefill commits the first token, blocks of 4 the rest
    assert len(last["iterations"]) == blocks and all(1 <= i <= 4 for i in last["iterations"])

    vla = VLAPolicy.from_pretrained(so101_checkpoint.parent / "final")  # the trainer's own folder, one call
    sample = samples_from_lerobot(dataset, 5, episodes=[0])[20]
    args = (sample.images, sample.instruction, sample.state)
    ar, _ = vla.predict_action_chunk(*args, decoding="autoregressive", on_malformed="constrained")
    jacobi, _ = vla.predict_action_chunk(*args, decoding="jacobi", on_malformed="constrained")
    np.testing.assert_array_equal(ar, jacobi)
    assert ar.shape == (5, 4) and np.isfinite(ar).all()


def test_state_noise_reaches_training_batches_only(so101_checkpoint, so101_dataset):
    """``state_noise`` perturbs the state in train mode (the loss moves), never in eval mode; without it
    train and eval mode give the same loss (the negative control: nothing else is random)."""
    dataset = load_lerobot_dataset(so101_dataset)
    batch = _observation(dataset, 20)
    chunk = samples_from_lerobot(dataset, 5, episodes=[0])[20].actions
    batch["action"] = torch.as_tensor(chunk, dtype=torch.float32)[None]
    config = PreTrainedConfig.from_pretrained(str(so101_checkpoint))
    config.state_noise = 0.5

    def losses(policy: PDVLAPolicy, train: bool) -> list[float]:
        policy.train(train)
        with torch.no_grad():
            return [policy.forward(batch)[0].item() for _ in range(3)]

    noisy = PDVLAPolicy.from_pretrained(str(so101_checkpoint), config=config)
    clean = losses(noisy, train=False)
    assert len(set(clean)) == 1
    perturbed = losses(noisy, train=True)
    assert len(set(perturbed)) == 3 and clean[0] not in perturbed
    plain = PDVLAPolicy.from_pretrained(str(so101_checkpoint))
    assert losses(plain, train=True) == clean


def test_state_noise_resumes_with_lerobots_rng_state(so101_checkpoint, so101_dataset):
    """lerobot-train checkpoints the global RNG states and restores them on ``--resume`` into a policy built
    afresh; the noise must continue from there, not restart (a generator seeded in the policy would
    repeat the first step's noise: the negative control), and it follows ``set_seed``."""
    from lerobot.utils.random_utils import get_rng_state, set_rng_state, set_seed

    dataset = load_lerobot_dataset(so101_dataset)
    batch = _observation(dataset, 20)
    batch["action"] = torch.as_tensor(samples_from_lerobot(dataset, 5, episodes=[0])[20].actions)[None].float()
    config = PreTrainedConfig.from_pretrained(str(so101_checkpoint))
    config.state_noise = 0.5

    def step(policy: PDVLAPolicy) -> float:
        with torch.no_grad():
            return policy.train().forward(batch)[0].item()

    set_seed(7)
    first = PDVLAPolicy.from_pretrained(str(so101_checkpoint), config=config)
    step_1 = step(first)
    checkpoint = get_rng_state()
    step_2 = step(first)
    resumed = PDVLAPolicy.from_pretrained(str(so101_checkpoint), config=config)
    set_rng_state(checkpoint)
    assert step(resumed) == step_2 != step_1
    set_seed(7)
    assert step(resumed) == step_1


def test_select_action_queues_n_action_steps(so101_checkpoint, so101_dataset):
    policy = PDVLAPolicy.from_pretrained(str(so101_checkpoint))
    configure(policy, Setting("jacobi", chunk_size=3))
    obs = _observation(load_lerobot_dataset(so101_dataset), 0)
    actions = [policy.select_action(obs) for _ in range(7)]
    assert len(policy.decode_log) == 3  # model calls at steps 0, 3 and 6
    chunk = policy.predict_action_chunk(obs)[0]
    assert torch.equal(torch.stack([a[0] for a in actions[:3]]), chunk[:3])


def test_closed_loop_jacobi_gives_ar_actions_on_every_seed(so101_checkpoint):
    policy = PDVLAPolicy.from_pretrained(str(so101_checkpoint))
    settings = [Setting("autoregressive", chunk_size=5), Setting("jacobi", 21, "random", 5),
                Setting("jacobi", 4, "random", 5), Setting("jacobi", 21, "warm_start", 5)]  # fmt: skip
    records = evaluate(policy, lambda: make_so101_env(32, max_steps=12), "so101", settings, [0, 1], progress=False)
    assert [r["same_actions_as_ar"] for r in records] == [None, True, True, True]
    ar = records[0]
    assert ar["forward_passes_per_chunk"] == 20 and ar["avg_episode_length"] == 12
    for r in records:  # Hz and tokens/s are the delivered actions and tokens over the policy's compute
        assert r["hz"] == pytest.approx(r["episodes"] * r["avg_episode_length"] / r["compute_time_s"])
        assert r["tokens_per_s"] == pytest.approx(r["chunks"] * 21 / r["compute_time_s"])


def test_closed_loop_approximate_settings_are_labelled_and_k0_is_exact(so101_checkpoint):
    """bin_tolerance / early_exit reach the decoder through LeRobot's select_action: k=0 gives AR's actions,
    the approximate rows are labelled and kept apart from the exactness check."""
    policy = PDVLAPolicy.from_pretrained(str(so101_checkpoint))
    settings = [Setting("autoregressive", chunk_size=5), Setting("jacobi", 21, "warm_start", 5),
                Setting("jacobi", 21, "warm_start", 5, bin_tolerance=0),
                Setting("jacobi", 21, "warm_start", 5, bin_tolerance=4),
                Setting("jacobi", 21, "warm_start", 5, early_exit=3)]  # fmt: skip
    records = evaluate(policy, lambda: make_so101_env(32, max_steps=12), "so101", settings, [0, 1], progress=False)
    labels = [r["setting"] for r in records]
    assert labels[3:] == ["Jacobi h21 warm_start k4 c5", "Jacobi h21 warm_start exit<3 c5"]
    assert [r["approximate"] for r in records] == [False, False, False, True, True]
    assert records[2]["same_actions_as_ar"] is True and records[1]["same_actions_as_ar"] is True
    assert isinstance(policy.vla.acceptance_rule(4), pg.BinTolerance)
    assert policy.vla.acceptance_rule(4).bins.ge(0).sum() == 256


def test_early_exit_keeps_chunks_well_formed_through_the_exact_grammar_redecode():
    """Early exit keeps guesses as they stand, an end token in the wrong place among them; the grammar's re-decode
    of such a chunk is exact (the rule is dropped there), so the chunk comes back well formed. Seed 0 of the shipped
    policy raised 'constrained decoding still produced malformed chunks' before."""
    from pdvla_generate.policies import checkpoint_path
    from pdvla_generate.sim.tasks import sim_env

    policy = PDVLAPolicy.from_pretrained(str(checkpoint_path("so101_pdvla_dagger")))
    settings = [Setting("jacobi", 21, "warm_start", 5, "ngram", early_exit=3)]
    (record,) = evaluate(policy, sim_env("so101").make, "so101", settings, [0], progress=False)
    assert record["episodes"] == 1 and record["approximate"]


def test_closed_loop_compiled_settings_give_ar_actions(so101_checkpoint):
    """PDVLAConfig.compile through LeRobot's select_action: transformers' compiled AR and Jacobi's compiled path;
    the eager AR is the reference whatever the order, and compiled Jacobi's ratio is taken to compiled AR."""
    from pdvla_generate.sim.cli import demo_ratios

    policy = PDVLAPolicy.from_pretrained(str(so101_checkpoint))
    settings = [Setting("autoregressive", chunk_size=5, compiled=True), Setting("autoregressive", chunk_size=5),
                Setting("jacobi", 21, "warm_start", 5, "ngram", compiled=True)]  # fmt: skip
    records = evaluate(policy, lambda: make_so101_env(32, max_steps=12), "so101", settings, [0, 1], progress=False)
    assert [r["setting"] for r in records] == ["AR c5 compiled", "AR c5", "Jacobi h21 warm_start+ngram c5 compiled"]
    assert [r["same_actions_as_ar"] for r in records] == [True, None, True]
    assert records[2]["compiled"] and records[2]["forward_passes_per_chunk"] < 20
    assert records[0]["warmup_s"] > 0 and records[1]["warmup_s"] is None  # compilation is kept out of the Hz
    (line,) = demo_ratios(records)
    assert f"{records[2]['hz'] / records[0]['hz']:.2f}x AR" in line


def test_same_actions_check_can_fail():
    from pdvla_generate.sim.evaluate import EpisodeResult

    chunk = {"prefill_time_s": 0.01, "decode_time_s": 0.01, "detokenize_time_s": 0.0, "new_tokens": 21,
             "batch_size": 1, "forward_passes": 5, "fixed_tokens": 1}  # fmt: skip
    ar = [EpisodeResult(0, False, 2, np.zeros((2, 4)), [chunk])]
    jacobi = [EpisodeResult(0, False, 2, np.array([[0, 0, 0, 0], [0, 0, 1e-6, 0]]), [chunk])]
    assert summarize("so101", Setting("jacobi"), jacobi, ar)["same_actions_as_ar"] is False
    assert summarize("so101", Setting("jacobi"), ar, ar)["same_actions_as_ar"] is True


def test_eval_command_writes_the_results_contract(so101_checkpoint, tmp_path, monkeypatch):
    from pdvla_generate.sim import cli, tasks
    from pdvla_generate.sim.evaluate import RECORD_KEYS

    short = tasks.SimEnv("so101", "t", 10, "so101", lambda: make_so101_env(32, max_steps=8), None)
    monkeypatch.setitem(tasks.ENVS, "so101", lambda: short)
    cli.main(["eval", "--run", f"so101={so101_checkpoint}", "--episodes", "1", "--out", str(tmp_path)])
    payload = json.loads((tmp_path / "sim_eval.json").read_text())
    assert set(payload) >= {"machine", "runs"} and payload["machine"]["cpu_count"]
    runs = payload["runs"]
    assert [r["setting"] for r in runs][:2] == ["AR c5", "Jacobi h4 random c5"]
    for record in runs:
        assert set(RECORD_KEYS) <= set(record)
        assert 0.0 <= record["success_rate"] <= 1.0 and record["episodes"] == 1
        assert record["same_actions_as_ar"] is (None if record["decoding"] == "autoregressive" else True)
    assert {r["chunk_size"] for r in runs} == {1, 5} and {r["horizon"] for r in runs} >= {4, 16, 21}
    for name in ("sim_eval.md", "sim_eval_success_hz.png", "sim_eval_speed.png"):
        assert (tmp_path / name).stat().st_size > 0
    with pytest.raises(SystemExit):
        cli.main(["eval", "--run", "mars=somewhere", "--out", str(tmp_path)])


def test_plots_give_each_run_its_own_panel(tmp_path):
    """Hz is comparable only within a run, so the plots group records by env, policy and run."""
    from pdvla_generate.sim.evaluate import plot_results, run_groups

    def record(env, policy, run_id, setting, hz):
        return {"env": env, "policy": policy, "run_id": run_id, "setting": setting, "success_rate": 0.5, "hz": hz,
                "tokens_per_s": hz * 4, "tokens_per_s_min": hz, "tokens_per_s_max": hz * 8}  # fmt: skip

    records = [record("so101", "checkpoints/a", "r1", "AR c5", 90.0),
               record("aloha", "runs/b/lerobot", "r2", "AR c5", 30.0),
               record("so101", "checkpoints/a", "r1", "Jacobi h21 random c5", 120.0),
               record("so101", "checkpoints/a", None, "AR c1", 18.0)]  # fmt: skip
    groups = run_groups(records)
    assert list(groups) == ["so101 · a · run r1", "aloha · b · run r2", "so101 · a"]
    assert [r["setting"] for r in groups["so101 · a · run r1"]] == ["AR c5", "Jacobi h21 random c5"]
    for path in plot_results(records, tmp_path):
        assert path.stat().st_size > 0 and not list(tmp_path.glob(".*.tmp*"))


def test_train_can_fine_tune_a_trained_policy(so101_dataset, so101_checkpoint, tmp_path):
    """``pdvla sim train --init-from``: zero steps from a checkpoint export exactly its weights."""
    from pdvla_generate.lerobot.modeling_pdvla import PDVLAPolicy
    from pdvla_generate.sim.train import train_policy

    folder = train_policy(so101_dataset, tmp_path, steps=0, batch_size=4, init_from=so101_checkpoint)
    start, tuned = PDVLAPolicy.from_pretrained(str(so101_checkpoint)), PDVLAPolicy.from_pretrained(str(folder))
    a, b = start.model.state_dict(), tuned.model.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
