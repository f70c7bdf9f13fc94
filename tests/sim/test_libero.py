"""LIBERO through LeRobot's env: the offline, prompt-free install, the cheap frames and flat state, the scripted
expert, the shipped 37-token policy, and a smoke run of ``pdvla bench suite`` (``lerobot-eval``) on one task."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("libero")

from lerobot.processor.env_processor import LiberoProcessorStep  # noqa: E402

from pdvla_generate.lerobot.envs import LiberoPDVLAEnv  # noqa: E402
from pdvla_generate.policies import checkpoint_path  # noqa: E402
from pdvla_generate.sim.episodes import ENV_STATE, IMAGE_PREFIX, STATE  # noqa: E402
from pdvla_generate.sim.libero import (  # noqa: E402
    LiberoCycle,
    LiberoTask,
    collect_libero_episode,
    parse_tasks,
    resolve_libero_tasks,
)

BIN = Path(sys.executable).parent
SHIPPED = checkpoint_path("libero_object_pdvla")


def _fresh_home(tmp_path: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("LIBERO_CONFIG_PATH", "XDG_CACHE_HOME")}
    return {**env, "HOME": str(tmp_path)}


def test_import_writes_libero_config_without_asking(tmp_path):
    """With no config file and no stdin, ``import libero.libero`` dies on its question (negative control);
    through ``sim.libero`` it imports, writes the path file once and points at the installed assets."""
    env = _fresh_home(tmp_path)
    stock = subprocess.run([sys.executable, "-c", "import libero.libero"], env=env, stdin=subprocess.DEVNULL,
                           capture_output=True, text=True, timeout=300)  # fmt: skip
    assert stock.returncode != 0 and "EOFError" in stock.stderr
    (tmp_path / ".libero").rmdir()  # libero made it before asking
    code = (
        "from pdvla_generate.sim.libero import ensure_offline_libero; import libero.libero as L; "
        "print(ensure_offline_libero()); print(L.get_libero_path('bddl_files')); print(L.get_assets_path())"
    )
    ours = subprocess.run([sys.executable, "-c", code], env=env, stdin=subprocess.DEVNULL, capture_output=True,
                          text=True, timeout=300)  # fmt: skip
    assert ours.returncode == 0, ours.stderr[-2000:]
    assets, bddl, used = ours.stdout.split()[-3:]
    assert (tmp_path / ".cache/pdvla_generate/libero/config.yaml").is_file()
    assert Path(bddl, "libero_object").is_dir() and used == assets and Path(assets, "scenes").is_dir()


def test_task_names_and_refusals():
    suite, ids = resolve_libero_tasks("libero_object")
    assert ids == list(range(10)) and "alphabet soup" in suite.get_task(0).language
    assert parse_tasks("libero_object/3, 7") == ("libero_object", [3, 7])
    with pytest.raises(ValueError, match="unknown LIBERO suite 'libero_objekt'.*libero_object"):
        resolve_libero_tasks("libero_objekt")
    with pytest.raises(ValueError, match="tasks 0..9"):
        resolve_libero_tasks("libero_object", [10])
    with pytest.raises(ValueError, match="SUITE/ID"):
        parse_tasks("libero_object/three")


def test_cli_refuses_bad_tasks_before_recording(tmp_path):
    done = subprocess.run([str(BIN / "pdvla"), "sim", "record", "--env", "libero", "--tasks", "libero_object/12",
                           "--episodes", "1", "--out", str(tmp_path / "d")], capture_output=True, text=True,
                          timeout=300)  # fmt: skip
    assert done.returncode != 0 and "tasks 0..9" in done.stderr and not (tmp_path / "d").exists()
    wraps = subprocess.run([str(BIN / "pdvla"), "sim", "record", "--env", "libero", "--tasks", "libero_object/0",
                            "--episodes", "10", "--out", str(tmp_path / "d")], capture_output=True, text=True,
                           timeout=300)  # fmt: skip
    assert wraps.returncode != 0 and "init states 0-49" in wraps.stderr and not (tmp_path / "d").exists()


def test_one_cheap_camera_upright_frames_and_lerobots_state():
    """One camera at the asked size, drawn without shadows or multisampling into a buffer of that size; the frame
    is the raw one turned 180 degrees and ``agent_pos`` is what LeRobot's LiberoProcessorStep computes."""
    suite, _ = resolve_libero_tasks("libero_object")
    env = LiberoTask(suite, 0, "libero_object", image_size=32, max_steps=3)
    try:
        obs, _ = env.reset(seed=0)
        raw = env._env.env._get_observations()
        inner = env.robosuite_env
        cameras, quality = list(inner.camera_names), inner.sim.model._model.vis
        rendering = (quality.quality.shadowsize, quality.quality.offsamples, quality.global_.offwidth)
        flags = [env.step(np.zeros(7))[3] for _ in range(3)]
    finally:
        env.close()
    assert cameras == ["agentview"] and set(obs["pixels"]) == {"image"}
    assert obs["pixels"]["image"].shape == (32, 32, 3) and obs["pixels"]["image"].std() > 0
    np.testing.assert_array_equal(obs["pixels"]["image"], raw["agentview_image"][::-1, ::-1])
    assert rendering == (0, 0, 32)
    quat = torch.as_tensor(raw["robot0_eef_quat"][None])
    expected = np.concatenate([raw["robot0_eef_pos"], LiberoProcessorStep()._quat2axisangle(quat)[0].numpy(),
                               raw["robot0_gripper_qpos"]])  # fmt: skip
    np.testing.assert_allclose(obs["agent_pos"], expected, atol=1e-5)
    state = obs["environment_state"]
    np.testing.assert_allclose(state[10:13], state[0:3] - raw["robot0_eef_pos"], atol=1e-5)  # object - hand
    assert flags == [False, False, True]


def test_expert_solves_a_task_into_the_env_configs_features():
    config = LiberoPDVLAEnv(task="libero_object", image_size=32)
    cycle = LiberoCycle("libero_object/0", first_state=5, image_size=32)
    try:
        (seed,) = cycle.seeds(1)
        env = cycle.env_for(seed)
        assert env.init_state_id == 5
        episode = collect_libero_episode(seed, env)
    finally:
        cycle.close()
    assert episode.success and 40 < len(episode) < config.episode_length
    assert episode.task == "pick up the alphabet soup and place it in the basket"
    shapes = {k: tuple(f.shape) for k, f in config.features.items()}
    frame = episode.frames[0]
    assert shapes["agent_pos"] == frame[STATE].shape and shapes["environment_state"] == frame[ENV_STATE].shape
    assert shapes["pixels/image"] == frame[IMAGE_PREFIX + "image"].shape and shapes["action"] == (7,)
    gripper = np.array([f["action"][6] for f in episode.frames])
    assert gripper[0] == -1.0 and (gripper == 1.0).any()  # opens, then closes on the object


def test_shipped_policy_decodes_the_papers_37_token_chunks():
    config = json.loads((SHIPPED / "config.json").read_text())
    suite, ids = resolve_libero_tasks("libero_object")
    assert sorted(config["tasks"]) == sorted(suite.get_task(t).language for t in ids)
    assert config["chunk_size"] == 5 and config["output_features"]["action"]["shape"] == [7]  # 5 x 7 + 2 = 37
    assert sum(p.stat().st_size for p in SHIPPED.iterdir()) < 5_000_000


def test_suite_through_lerobot_eval_at_the_papers_horizon(tmp_path):
    """``pdvla bench suite --env libero_pdvla`` on one task: lerobot-eval runs AR and Jacobi at n = 7 (a few
    steps, one episode each); the call logs show the paper's 37-token chunks and Jacobi decoding AR's tokens."""
    out = tmp_path / "libero.json"
    done = subprocess.run(
        [str(BIN / "pdvla"), "bench", "suite", "--policy", str(SHIPPED), "--env", "libero_pdvla",
         "--tasks", "libero_object/0", "--episodes", "1", "--settings", "", "--horizons", "7",
         "--lerobot-arg=--env.episode_length=10", "--out", str(out), "--no-progress"],
        capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    records = {r["setting"]: r for r in json.loads(out.read_text())["records"]}
    assert set(records) == {"ar", "jacobi_h7"} and records["ar"]["task"] == "libero_object/0"
    # l = 5 x 7 + 2 = 37: the begin token closes the prompt, so 35 action tokens and the end token are decoded
    assert records["ar"]["tokens_per_chunk"] == 36 and records["ar"]["passes_per_chunk"] == 35
    assert records["jacobi_h7"]["same_actions_as_ar"] == [True] and records["jacobi_h7"]["chunks"] >= 2
