"""Meta-World through LeRobot's env: task names, the expert, the recorded multi-task dataset, and a smoke run of
``pdvla bench suite`` (``lerobot-eval`` itself, AR against Jacobi) on one task."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("metaworld")

from lerobot.envs.metaworld import TASK_DESCRIPTIONS, MetaworldEnv  # noqa: E402

from pdvla_generate.lerobot.envs import MetaWorldPDVLAEnv  # noqa: E402
from pdvla_generate.policies import checkpoint_path  # noqa: E402
from pdvla_generate.sim.episodes import ENV_STATE, IMAGE_PREFIX, STATE  # noqa: E402
from pdvla_generate.sim.metaworld import (  # noqa: E402
    MT10,
    MetaWorldTask,
    collect_metaworld_episode,
    resolve_tasks,
)
from pdvla_generate.sim.record import load_lerobot_dataset  # noqa: E402

BIN = Path(sys.executable).parent
TASKS = ("reach-v3", "drawer-close-v3")  # the metaworld_dataset fixture's
SHIPPED = checkpoint_path("metaworld_mt10_pdvla")


def test_task_names_groups_and_refusals():
    assert resolve_tasks("mt10") == list(MT10) and len(MT10) == 10
    assert all(t in TASK_DESCRIPTIONS for t in MT10)
    assert resolve_tasks("metaworld-reach-v3,mt10")[:2] == ["reach-v3", "push-v3"]  # no repeats, order kept
    with pytest.raises(ValueError, match="unknown Meta-World task 'reach'.*reach-v3"):
        resolve_tasks("reach")
    with pytest.raises(ValueError, match="no Meta-World task"):
        resolve_tasks(" , ")


def test_cli_refuses_bad_tasks_before_recording(tmp_path):
    def record(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([str(BIN / "pdvla"), "sim", "record", *args, "--episodes", "1", "--out",
                               str(tmp_path / "d")], capture_output=True, text=True, timeout=300)  # fmt: skip

    bad = record("--env", "metaworld", "--tasks", "reach")
    assert bad.returncode != 0 and "unknown Meta-World task 'reach'" in bad.stderr
    wrong_env = record("--env", "so101", "--tasks", "reach-v3")
    assert wrong_env.returncode != 0 and "--tasks is for --env metaworld" in wrong_env.stderr
    assert not (tmp_path / "d").exists()


def test_frames_are_the_configured_size_unlike_the_stock_env():
    """LeRobot's MetaworldEnv takes observation_width/height but renders metaworld's 480 x 480 (negative
    control: if LeRobot fixes it, this says so); the wrapper renders the size it reports."""
    stock = MetaworldEnv(task="reach-v3", obs_type="pixels_agent_pos", observation_width=32, observation_height=32)
    ours = MetaWorldTask("reach-v3", image_size=32)
    try:
        assert stock.reset(seed=0)[0]["pixels"].shape == (480, 480, 3)
        obs, _ = ours.reset(seed=0)
        assert obs["pixels"]["top"].shape == (32, 32, 3) and obs["pixels"]["top"].std() > 0
        assert ours._env.model.vis.quality.shadowsize == 0
    finally:
        stock.close()
        ours.close()


def test_expert_episode_matches_the_env_config_and_the_raw_state():
    config = MetaWorldPDVLAEnv(task="reach-v3", image_size=32, episode_length=150)
    env = MetaWorldTask("reach-v3", **config.gym_kwargs)
    try:
        episode = collect_metaworld_episode(3, env)
        raw = env._raw
    finally:
        env.close()
    assert episode.success and 10 < len(episode) < 150
    assert episode.task == TASK_DESCRIPTIONS["reach-v3"]
    frame = episode.frames[0]
    shapes = {k: tuple(f.shape) for k, f in config.features.items()}
    assert shapes["agent_pos"] == frame[STATE].shape and shapes["environment_state"] == frame[ENV_STATE].shape
    assert shapes["pixels/top"] == frame[IMAGE_PREFIX + "top"].shape
    last = episode.frames[-1][ENV_STATE]
    assert raw is not None and np.isfinite(last).all()
    np.testing.assert_allclose(last[13:16], last[0:3] - episode.frames[-1][STATE][:3], atol=1e-6)  # object - hand


def test_episode_length_truncates():
    env = MetaWorldTask("reach-v3", image_size=16, max_steps=5)
    try:
        env.reset(seed=0)
        flags = [env.step(np.zeros(4, np.float32))[3] for _ in range(5)]
    finally:
        env.close()
    assert flags == [False] * 4 + [True]


def test_one_dataset_holds_every_task_with_its_description(metaworld_dataset):
    dataset = load_lerobot_dataset(metaworld_dataset)
    assert sorted(dataset.meta.tasks.index) == sorted(TASK_DESCRIPTIONS[t] for t in TASKS)
    assert dataset.meta.features[ENV_STATE]["shape"] == (19,)


def test_shipped_policy_fits_the_budget_and_knows_mt10():
    config = json.loads((SHIPPED / "config.json").read_text())
    assert sorted(config["tasks"]) == sorted(TASK_DESCRIPTIONS[t] for t in MT10)
    assert sum(p.stat().st_size for p in SHIPPED.iterdir()) < 5_000_000  # the package's budget per checkpoint


def test_suite_through_lerobot_eval_gives_ar_actions(tmp_path):
    """``pdvla bench suite`` on one task with the shipped MT10 policy: lerobot-eval runs AR and Jacobi (a few
    steps, one episode each), the policy's call logs show Jacobi decoded AR's tokens; the records, table and
    plot are written."""
    checkpoint = SHIPPED
    out = tmp_path / "metaworld.json"
    done = subprocess.run(
        [str(BIN / "pdvla"), "bench", "suite", "--policy", str(checkpoint), "--tasks", "reach-v3", "--episodes", "1",
         "--settings", "jacobi", "--lerobot-arg=--env.episode_length=12",
         "--out", str(out), "--no-progress"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    report = json.loads(out.read_text())
    records = {r["setting"]: r for r in report["records"]}
    assert set(records) == {"ar", "jacobi"} and all(r["task"] == "reach-v3" for r in records.values())
    assert records["jacobi"]["same_actions_as_ar"] == [True] and records["ar"]["episodes"] == 1
    assert records["ar"]["passes_per_chunk"] == records["ar"]["tokens_per_chunk"] - 1  # AR: one pass a token
    assert records["jacobi"]["chunks"] == records["ar"]["chunks"] >= 1
    assert out.with_suffix(".md").exists() and out.with_suffix(".png").stat().st_size > 0

    # a suite measured in parts: --append adds another task's records after the first's, and refuses a run
    # that would pool another experiment into the same table
    command = [str(BIN / "pdvla"), "bench", "suite", "--policy", str(checkpoint), "--tasks", "push-v3",
               "--settings", "jacobi", "--lerobot-arg=--env.episode_length=12", "--out", str(out), "--no-progress",
               "--append"]  # fmt: skip
    done = subprocess.run([*command, "--episodes", "1"], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    merged = json.loads(out.read_text())
    assert [(r["task"], r["setting"]) for r in merged["records"]] == [
        ("reach-v3", "ar"), ("reach-v3", "jacobi"), ("push-v3", "ar"), ("push-v3", "jacobi")
    ]  # fmt: skip
    assert merged["records"][:2] == report["records"] and merged["overall"][0]["tasks"] == 2
    refused = subprocess.run([*command, "--episodes", "2"], capture_output=True, text=True, timeout=600)
    assert refused.returncode != 0 and "measured with episodes_per_task=1" in refused.stderr
    assert json.loads(out.read_text()) == merged  # the refused run wrote nothing


def test_dagger_labels_are_the_experts():
    """``pdvla sim dagger --env metaworld``: executing every label (beta = 1) retraces the expert's own
    demonstration, label for label; with the policy's actions (beta = 0) the states leave it."""
    from pdvla_generate.policies import load_lerobot_policy
    from pdvla_generate.sim.dagger import dagger_episode
    from pdvla_generate.sim.episodes import ACTION

    policy = load_lerobot_policy(SHIPPED)
    env = MetaWorldTask("push-v3", image_size=64, max_steps=8)
    try:
        demo = collect_metaworld_episode(3, env)
        expert = dagger_episode(policy, env, seed=3, beta=1.0)
        own = dagger_episode(policy, env, seed=3, beta=0.0)
    finally:
        env.close()
    assert len(demo) == len(expert) == len(own) == 8 and own.task == TASK_DESCRIPTIONS["push-v3"]
    for a, b in zip(demo.frames, expert.frames):
        np.testing.assert_array_equal(a[ACTION], b[ACTION])
        np.testing.assert_array_equal(a[STATE], b[STATE])
    assert not np.array_equal(own.frames[-1][STATE], demo.frames[-1][STATE])
