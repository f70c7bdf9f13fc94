"""Deployment through LeRobot's own tools: the sim robot, ``lerobot-rollout`` (sync and RTC), the async policy
server and robot client over 127.0.0.1 (pdvla and pi0_fast with Jacobi), and the faults: a server restart
mid-episode, a server that stays away, a malformed observation. Every loop here is bounded (short
episodes, timeouts on every process), and every server listens on loopback only."""

import json
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import grpc
import numpy as np
import pytest
import torch
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedObservation, map_robot_keys_to_lerobot_features
from lerobot.robots.utils import make_robot_from_config
from lerobot.transport import services_pb2, services_pb2_grpc
from lerobot.transport.utils import send_bytes_in_chunks
from lerobot.utils.constants import ACTION, OBS_STATE
from lerobot.utils.import_utils import register_third_party_plugins

from pdvla_generate.deploy.bench import DECODERS, free_port, summarize, wait_for_port
from pdvla_generate.deploy.camera import SimCamera
from pdvla_generate.deploy.config_sim_robot import PDVLASimRobotConfig
from pdvla_generate.deploy.server import (
    DEFAULT_HOST,
    allow_policies,
    decoder_overrides,
    observation_problems,
    server_config,
)
from pdvla_generate.deploy.sim_robot import PDVLASimRobot
from pdvla_generate.deploy.sim_specs import SIM_SPECS
from pdvla_generate.lerobot.modeling_pdvla import PDVLAPolicy
from pdvla_generate.policies import checkpoint_path
from pdvla_generate.vla.modeling_vla import shifted_chunk

HERE = Path(__file__).parent
BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
POLICY = checkpoint_path("so101_pdvla_dagger")
ROLLOUT = ["--fps=10", "--return_to_initial_position=false", "--play_sounds=false"]


def _robot_args(record_dir: Path, **options) -> list[str]:
    settings = {"sim": "so101", "seed": 7, "episodes": 1, "episode_ticks": 15, "realtime": "false", **options}
    return ["--robot.type=pdvla_sim", f"--robot.record_dir={record_dir}"] + [
        f"--robot.{key}={value}" for key, value in settings.items()
    ]


def _episodes(record_dir: Path) -> list[dict]:
    return json.loads((record_dir / "episodes.json").read_text())["episodes"]


def _module(name: str, *args: str) -> list[str]:
    return [sys.executable, "-m", f"pdvla_generate.deploy.{name}", *args]


def _run(command: list[str], log: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    with open(log, "w") as out:
        done = subprocess.run(command, stdout=out, stderr=subprocess.STDOUT, env=ENV, timeout=timeout, cwd=log.parent)
    assert done.returncode == 0, log.read_text()[-3000:]
    return done


def _wait_for(condition, timeout_s: float, what: str, process: subprocess.Popen | None = None) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if process is not None and process.poll() is not None:
            raise AssertionError(f"the process exited (code {process.returncode}) before {what}")
        if time.monotonic() > deadline:
            raise AssertionError(f"no {what} in {timeout_s:.0f} s")
        time.sleep(0.2)


class Server:
    """Our policy-server launcher in its own process on a free loopback port, stopped on exit."""

    def __init__(self, log: Path, decoder: str | None = None, command: list[str] | None = None,
                 port: int | None = None, env: dict | None = None):  # fmt: skip
        self.port = port or free_port()
        self.log = log
        base = command or _module("server")
        options = [f"--policy.{key}={value}" for key, value in DECODERS[decoder].items()] if decoder else []
        self.process = subprocess.Popen(
            [*base, f"--port={self.port}", "--fps=10", *options], stdout=open(log, "a"), stderr=subprocess.STDOUT,
            env=env or ENV, cwd=log.parent,  # LeRobot writes its own logs/ folder into the working directory
        )  # fmt: skip
        wait_for_port(self.port, self.process)

    def text(self) -> str:
        return self.log.read_text()

    def stop(self, sig: int = signal.SIGTERM) -> None:
        if self.process.poll() is None:
            self.process.send_signal(sig)
            self.process.wait(timeout=30)

    def __enter__(self) -> "Server":
        return self

    def __exit__(self, *exc) -> None:
        self.stop(signal.SIGKILL)


def _client(server: Server, record_dir: Path, **robot) -> list[str]:
    return _module(
        "client", *_robot_args(record_dir, **robot), f"--server_address=127.0.0.1:{server.port}", "--policy_type=pdvla",
        f"--pretrained_name_or_path={POLICY}", "--actions_per_chunk=5", "--fps=10", f"--record_dir={record_dir}",
    )  # fmt: skip


# --- the robot ---------------------------------------------------------------------------------------------


def test_robot_is_found_by_lerobot_and_reports_its_features(tmp_path):
    register_third_party_plugins()
    robot = make_robot_from_config(PDVLASimRobotConfig(sim="so101", realtime=False, record_dir=tmp_path))
    assert isinstance(robot, PDVLASimRobot)
    features = map_robot_keys_to_lerobot_features(robot)
    assert features["observation.state"]["shape"] == (27,)  # 15 agent values, then the 12 of block and goal
    assert features["observation.images.front"]["shape"] == (64, 64, 3)
    with pytest.raises(ConnectionError, match="connect"):
        robot.get_observation()
    robot.connect()
    try:
        observation = robot.get_observation()
        assert set(observation) == set(robot.observation_features)
        assert observation["front"].dtype == np.uint8 and observation["front"].shape == (64, 64, 3)
        assert observation_problems(observation, features) == []
        with pytest.raises(ValueError, match=r"lacks \['gripper.pos'\]"):
            robot.send_action({"x.vel": 0.0, "y.vel": 0.0, "z.vel": 0.0})
    finally:
        robot.disconnect()
    assert not robot.is_connected


def test_robot_records_each_episode_and_ignores_actions_once_done(tmp_path):
    config = PDVLASimRobotConfig(
        sim="so101", seed=3, episodes=2, episode_ticks=3, realtime=False, camera_process=True, stop_when_done=False,
        record_dir=tmp_path,
    )
    robot = PDVLASimRobot(config)
    robot.connect()
    hold = dict.fromkeys(robot.action_features, 0.0)
    try:
        for _ in range(6):
            robot.get_observation()
            robot.send_action(hold)
        assert robot.done
        robot.send_action({"x.vel": 1.0, "y.vel": 0.0, "z.vel": 0.0, "gripper.pos": 0.0})  # ignored
        assert robot.get_observation()["front"].shape == (64, 64, 3)  # still readable
    finally:
        robot.disconnect()
    episodes = _episodes(tmp_path)
    assert [e["seed"] for e in episodes] == [3, 4]
    assert [e["ticks"] for e in episodes] == [3, 3] and all(e["stalls"] == 0 for e in episodes)
    assert episodes[0]["action_digest"] == episodes[1]["action_digest"]  # the same three hold actions


def test_realtime_clock_holds_still_on_missed_ticks_and_never_runs_ahead():
    spec = SIM_SPECS["so101"]()
    np.testing.assert_array_equal(spec.hold(np.array([0.3, -0.2, 0.1, 0.7])), [0.0, 0.0, 0.0, 0.7])
    config = PDVLASimRobotConfig(sim="so101", episodes=1, episode_ticks=8, camera_process=False, stop_when_done=False)
    robot = PDVLASimRobot(config)
    robot.connect()
    move = {"x.vel": 1.0, "y.vel": 0.0, "z.vel": 0.0, "gripper.pos": 0.5}
    try:
        start = time.perf_counter()
        for _ in range(3):  # the clock starts at the first action; the next two wait for their ticks
            robot.send_action(move)
        assert time.perf_counter() - start >= 0.2 - 0.01
        assert robot._episode["stalls"] == 0
        time.sleep(0.35)  # ticks 3 and 4 pass with no action: both held, then the action goes at tick 5
        robot.send_action(move)
        stalls = robot._episode["stalls"]
        assert stalls >= 2 and robot._episode["ticks"] == 3 + stalls + 1
        time.sleep(0.45)  # the last ticks pass held: the episode ends inside the next send_action, which is ignored
        robot.send_action(move)
        assert robot.done and robot.episodes[0]["ticks"] == 8 and robot.episodes[0]["stalls"] == 8 - 4
    finally:
        robot.disconnect()


def test_camera_process_renders_the_state_it_was_sent():
    spec = SIM_SPECS["so101"]()
    env = spec.make_env()
    camera = SimCamera("so101")
    try:
        env.reset(seed=5)
        for _ in range(4):
            env.step(np.array([1.0, 0.5, -0.5, 0.2], dtype=np.float32), render=False)
        request = camera.capture(env.scene_state())
        image, age = camera.latest(since=request)
        assert age >= 0
        # the env's own render shows the kinematics of the last physics substep's start: a hair behind
        observed = env.observe(render=True)["pixels"][spec.camera]
        assert image.shape == observed.shape and (image != observed).any(-1).mean() < 0.05
        np.testing.assert_array_equal(image, env.render_scene(env.scene_state()))  # exactly the current positions
        env.reset(seed=6)  # negative control: another scene renders differently
        assert (env.observe(render=True)["pixels"][spec.camera] != image).any(-1).mean() > 0.05
    finally:
        camera.close()
        env.close()


def test_bad_robot_config_is_a_clear_error():
    with pytest.raises(ValueError, match="choose one of"):
        PDVLASimRobotConfig(sim="franka")
    with pytest.raises(ValueError, match="episodes must be >= 0"):
        PDVLASimRobotConfig(episodes=-1)


# --- the policy as LeRobot's deployment tools feed it ------------------------------------------------------


def test_policy_reads_a_robots_combined_state_and_an_empty_task():
    policy = PDVLAPolicy.from_pretrained(POLICY).eval()
    generator = torch.Generator().manual_seed(0)
    image = torch.rand(1, 3, 64, 64, generator=generator)
    agent, task_state = torch.rand(1, 15, generator=generator), torch.rand(1, 12, generator=generator)
    split = {"observation.images.front": image, OBS_STATE: agent, "observation.environment_state": task_state,
             "task": [policy.config.tasks[0]]}  # fmt: skip
    combined = {"observation.images.front": image, OBS_STATE: torch.cat([agent, task_state], -1), "task": ""}
    np.testing.assert_array_equal(policy.predict_action_chunk(split), policy.predict_action_chunk(combined))
    wrong = {**combined, OBS_STATE: combined[OBS_STATE][:, :26]}
    with pytest.raises(ValueError, match="hold 26 values per row; the policy reads 27"):
        policy.predict_action_chunk(wrong)


def test_warm_start_follows_the_steps_the_robot_ran():
    policy = PDVLAPolicy.from_pretrained(POLICY)
    policy.config.init = "warm_start"
    previous = np.random.default_rng(0).normal(size=(1, 5, 4))
    policy._previous = previous
    np.testing.assert_array_equal(policy._warm_start(), shifted_chunk(previous, 5))  # select_action: all ran
    policy.executed_steps = 2  # the async server's count
    np.testing.assert_array_equal(policy._warm_start(), shifted_chunk(previous, 2))
    left = torch.zeros(4, 4)  # RTC's left-over, zero-padded past its two real rows
    left[:2] = torch.as_tensor(previous[0, 3:])
    np.testing.assert_allclose(policy._left_over(left), shifted_chunk(previous, 3), rtol=1e-6)


# --- lerobot-rollout -----------------------------------------------------------------------------------------


def test_lerobot_rollout_sync_drives_the_robot_alike_with_ar_and_jacobi(tmp_path):
    digests = {}
    for name, seed in (("AR", 7), ("Jacobi", 7), ("AR_other_seed", 8)):
        record_dir = tmp_path / name
        options = DECODERS[name.split("_")[0]]
        overrides = [f"--policy.{key}={value}" for key, value in options.items()]
        arguments = [*_robot_args(record_dir, seed=seed), f"--policy.path={POLICY}", *overrides, *ROLLOUT]
        plain = name == "AR_other_seed"  # LeRobot's own console script, which finds the robot by its plugin
        _run([str(BIN / "lerobot-rollout"), *arguments] if plain else _module("rollout", *arguments),
             tmp_path / f"{name}.log")  # fmt: skip
        (episode,) = _episodes(record_dir)
        assert episode["ticks"] == 15 and episode["seed"] == seed
        if not plain:
            assert json.loads((record_dir / "rollout.json").read_text())["chunks"] == 3  # 5 actions per chunk
        digests[name] = episode["action_digest"]
    assert digests["Jacobi"] == digests["AR"]  # the same greedy chunks, so the same actions in the same states
    assert digests["AR_other_seed"] != digests["AR"]  # negative control: the digest sees the trajectory


def test_lerobot_rollout_starts_each_episode_from_its_own_observation(tmp_path):
    """The sim robot starts its next episode by itself; the rollout must then drop the rest of the last chunk
    (7 ticks: 3 of its 5 actions are left), so the second episode applies a fresh start's actions."""
    for name, options in (("two", {"episodes": 2}), ("fresh", {"seed": 8})):
        _run(_module("rollout", *_robot_args(tmp_path / name, episode_ticks=7, **options), f"--policy.path={POLICY}",
                     *ROLLOUT), tmp_path / f"{name}.log")  # fmt: skip
    first, second = _episodes(tmp_path / "two")
    (fresh,) = _episodes(tmp_path / "fresh")
    assert second["seed"] == fresh["seed"] == 8
    assert second["action_digest"] == fresh["action_digest"] != first["action_digest"]
    assert json.loads((tmp_path / "two" / "rollout.json").read_text())["chunks"] == 4


def test_rtc_queue_skips_only_the_actions_that_ran_while_a_chunk_was_decoded():
    """LeRobot 0.6.1's RTC queue skips a chunk's first ``real_delay`` actions even when none ran meanwhile (the
    queue was empty): a chunk slower to decode than it lasts was dropped whole. Patched, it keeps what did not run."""
    from lerobot.policies.rtc.action_queue import ActionQueue
    from lerobot.policies.rtc.configuration_rtc import RTCConfig

    from pdvla_generate.deploy.rollout import clamp_rtc_delay

    chunk = torch.arange(10.0).reshape(5, 2)

    def merged(consumed: int) -> list[float]:
        queue = ActionQueue(RTCConfig(enabled=True))
        queue.merge(chunk, chunk, real_delay=0, action_index_before_inference=0)
        before = queue.get_action_index()
        for _ in range(consumed):
            queue.get()
        queue.merge(chunk + 100, chunk + 100, real_delay=7, action_index_before_inference=before)  # 7 ticks
        return [] if queue.queue is None else queue.queue[:, 0].tolist()

    assert merged(0) == [] and merged(3) == []  # LeRobot 0.6.1: the whole chunk skipped, however few ran
    clamp_rtc_delay()
    clamp_rtc_delay()  # once is enough; twice changes nothing
    assert merged(0) == [100.0, 102.0, 104.0, 106.0, 108.0]  # nothing ran: nothing skipped
    assert merged(3) == [106.0, 108.0]  # three ran while it was decoded


def test_lerobot_rollout_rtc_decodes_with_jacobi_in_its_background_thread(tmp_path):
    record_dir = tmp_path / "rtc"
    overrides = [f"--policy.{key}={value}" for key, value in DECODERS["Jacobi"].items()]
    _run(_module("rollout", *_robot_args(record_dir, episode_ticks=20), f"--policy.path={POLICY}", *overrides,
                 "--inference.type=rtc", "--inference.queue_threshold=2", *ROLLOUT), tmp_path / "rtc.log")  # fmt: skip
    (episode,) = _episodes(record_dir)
    assert episode["ticks"] == 20
    assert json.loads((record_dir / "rollout.json").read_text())["chunks"] >= 4
    assert "RTC inference thread stopped" in (tmp_path / "rtc.log").read_text()


# --- the async pair ------------------------------------------------------------------------------------------


def test_server_binds_loopback_unless_told_and_accepts_our_policies():
    assert server_config([]).host == DEFAULT_HOST == "127.0.0.1"
    assert server_config(["--host=0.0.0.0"]).host == "0.0.0.0"
    assert {"pdvla", "pi0_fast"} <= set(allow_policies())
    overrides, rest = decoder_overrides(["--port=9", "--policy.decoding=jacobi", "--policy.horizon=8"])
    assert overrides == {"decoding": "jacobi", "horizon": 8} and rest == ["--port=9"]
    with pytest.raises(SystemExit, match="not a decoder option"):
        decoder_overrides(["--policy.temperature=0.5"])


def test_server_refuses_decoder_options_that_do_not_fit_and_keeps_serving(tmp_path):
    features = {"observation.state": {"dtype": "float32", "shape": (27,), "names": [f"s{i}" for i in range(27)]}}
    server = Server(tmp_path / "server.log", command=[*_module("server"), "--policy.init=zeros"])
    with server, grpc.insecure_channel(f"127.0.0.1:{server.port}") as channel:
        stub = services_pb2_grpc.AsyncInferenceStub(channel)
        setup = RemotePolicyConfig("pdvla", str(POLICY), features, actions_per_chunk=5)
        with pytest.raises(grpc.RpcError) as refused:
            stub.SendPolicyInstructions(services_pb2.PolicySetup(data=pickle.dumps(setup)), timeout=120)
        assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert "init must be one of" in refused.value.details()
        stub.Ready(services_pb2.Empty(), timeout=30)  # still up
        assert server.process.poll() is None


def test_async_pair_serves_pdvla_with_jacobi(tmp_path):
    record_dir = tmp_path / "run"
    with Server(tmp_path / "server.log", "Jacobi") as server:
        _run(_client(server, record_dir, episode_ticks=20), tmp_path / "client.log")
        assert server.process.poll() is None  # the client's exit leaves the server serving
    (episode,) = _episodes(record_dir)
    assert episode["ticks"] == 20
    record = json.loads((record_dir / "client.json").read_text())
    assert record["chunks"] >= 1 and not record["gave_up"] and all(0 < v < 30 for v in record["latency_s"])
    log = server.text()
    assert f"on {DEFAULT_HOST}:{server.port}" in log
    assert "serving PDVLAPolicy with jacobi (init=warm_start, refine=ngram) decoding" in log


def test_async_pair_runs_every_action_of_each_chunk_on_its_tick(tmp_path):
    """With the client asking only when its queue is empty (threshold 0) and the robot stepping once per action,
    the async pair must apply exactly the sync rollout's actions: each chunk from its first action on, the tick
    after its observation. LeRobot's numbering (``--lerobot_timing=true``, the negative control) gives a chunk
    the timestep of the action the robot had just run, so the client drops every chunk's first action."""
    digests = {}
    sync_dir = tmp_path / "sync"
    _run(_module("rollout", *_robot_args(sync_dir, episode_ticks=16), f"--policy.path={POLICY}", *ROLLOUT),
         tmp_path / "sync.log")  # fmt: skip
    digests["sync"] = _episodes(sync_dir)[0]["action_digest"]
    for name, extra in (("ours", []), ("lerobot", ["--lerobot_timing=true"])):
        record_dir = tmp_path / name
        with Server(tmp_path / f"{name}_server.log", command=[*_module("server"), *extra]) as server:
            _run([*_client(server, record_dir, episode_ticks=16), "--chunk_size_threshold=0"],
                 tmp_path / f"{name}_client.log")  # fmt: skip
        (episode,) = _episodes(record_dir)
        assert episode["ticks"] == 16
        digests[name] = episode["action_digest"]
    assert "LeRobot timing" in (tmp_path / "lerobot_server.log").read_text()
    assert digests["ours"] == digests["sync"]
    assert digests["lerobot"] != digests["sync"]


def test_client_starts_each_episode_from_its_own_observation(tmp_path):
    """Two short episodes through the async pair, then the second's seed alone: the second episode must apply
    the actions of a fresh start, so the chunk left in the queue when the first ended is dropped and a new
    one is decoded from the new scene (without that, 3 of the 5 actions of the first episode's second chunk
    would run in the second episode and only 3 chunks would be decoded)."""
    with Server(tmp_path / "server.log", "AR") as server:
        for name, options in (("two", {"episodes": 2}), ("fresh", {"seed": 8})):
            _run([*_client(server, tmp_path / name, episode_ticks=7, **options), "--chunk_size_threshold=0"],
                 tmp_path / f"{name}.log")  # fmt: skip
    first, second = _episodes(tmp_path / "two")
    (fresh,) = _episodes(tmp_path / "fresh")
    assert first["ticks"] == second["ticks"] == 7 and second["seed"] == fresh["seed"] == 8
    assert second["action_digest"] == fresh["action_digest"] != first["action_digest"]
    assert json.loads((tmp_path / "two" / "client.json").read_text())["chunks"] == 4


@pytest.fixture(scope="module")
def tiny_pi0_fast(tmp_path_factory) -> Path:
    """A reduced, random pi0_fast for the ALOHA robot, saved as a LeRobot checkpoint (weights, processors)."""
    from pdvla_generate.lerobot.pi0_fast_tiny import build_tiny_pi0_fast, save_tiny_pi0_fast

    folder = tmp_path_factory.mktemp("pi0_fast")
    spec = SIM_SPECS["aloha"]()
    state_dim, action_dim = len(spec.state_names), len(spec.action_names)
    policy = build_tiny_pi0_fast(folder / "tokenizers", action_dim=action_dim, state_dim=state_dim, chunk_size=10,
                                 image_shape=(3, *spec.image_shape), tokenizer_max_length=48, max_decoding_steps=40,
                                 end_bias=4.0)  # fmt: skip
    stats = {OBS_STATE: {"mean": torch.zeros(state_dim), "std": torch.ones(state_dim)},
             ACTION: {"mean": torch.zeros(action_dim), "std": torch.full((action_dim,), 0.05)}}  # fmt: skip
    return save_tiny_pi0_fast(policy, folder / "checkpoint", stats)


def test_async_pair_serves_pi0_fast_with_jacobi(tmp_path, tiny_pi0_fast):
    record_dir = tmp_path / "run"
    command = [sys.executable, str(HERE / "serve_tiny_pi0_fast.py"), str(tiny_pi0_fast)]
    with Server(tmp_path / "server.log", command=command, env={**ENV, "PDVLA_PI0_FAST": "jacobi"}) as server:
        client = _module(
            "client", *_robot_args(record_dir, sim="aloha", episode_ticks=25), "--policy_type=pi0_fast",
            f"--server_address=127.0.0.1:{server.port}", f"--pretrained_name_or_path={tiny_pi0_fast}",
            "--actions_per_chunk=10", "--fps=50", f"--record_dir={record_dir}", "--task=pick the cube",
        )  # fmt: skip
        _run(client, tmp_path / "client.log")
    (episode,) = _episodes(record_dir)
    assert episode["ticks"] == 25
    assert json.loads((record_dir / "client.json").read_text())["chunks"] >= 1
    assert "serving PI0FastPolicy with jacobi decoding" in server.text()


def test_client_reconnects_after_the_server_restarts_mid_episode(tmp_path):
    record_dir = tmp_path / "run"
    log = tmp_path / "server.log"
    server = Server(log, "AR")
    client_log = open(tmp_path / "client.log", "w")
    # three 15 s episodes: a restarted server once took 14 s to come up on a loaded CI host, past the end of one
    client = subprocess.Popen(_client(server, record_dir, episodes=3, episode_ticks=150, realtime="true"),
                              stdout=client_log, stderr=subprocess.STDOUT, env=ENV, cwd=tmp_path)  # fmt: skip
    try:
        _wait_for(lambda: log.read_text().count("Action chunk #") >= 2, 120, "action chunk", client)
        server.stop(signal.SIGKILL)  # a crash, mid-episode
        time.sleep(1.0)
        server = Server(log, "AR", port=server.port)
        assert client.wait(timeout=180) == 0, (tmp_path / "client.log").read_text()[-3000:]
    finally:
        client.kill()
        server.stop(signal.SIGKILL)
    episodes = _episodes(record_dir)
    assert len(episodes) == 3 and sum(e["stalls"] for e in episodes) >= 5  # it held still while the server was away
    record = json.loads((record_dir / "client.json").read_text())
    assert len(record["outages"]) == 1 and record["outages"][0] >= 1.0 and not record["gave_up"]
    assert "reconnected to the policy server" in (tmp_path / "client.log").read_text()


def test_client_stops_the_robot_when_the_server_stays_away_and_keeps_its_records(tmp_path):
    record_dir = tmp_path / "run"
    server = Server(tmp_path / "server.log", "AR")
    command = [*_client(server, record_dir, episodes=0, episode_ticks=5), "--reconnect_timeout_s=3"]
    client = subprocess.Popen(command, stdout=open(tmp_path / "client.log", "w"), stderr=subprocess.STDOUT, env=ENV,
                              cwd=tmp_path)  # fmt: skip
    try:
        _wait_for(lambda: (record_dir / "episodes.json").exists(), 120, "finished episode", client)
        server.stop(signal.SIGKILL)
        assert client.wait(timeout=60) == 1
    finally:
        client.kill()
    assert "stopping the robot" in (tmp_path / "client.log").read_text()
    assert json.loads((record_dir / "client.json").read_text())["gave_up"]
    assert len(_episodes(record_dir)) >= 1  # what finished before the outage is still there, whole


def _send(stub, payload: bytes) -> None:
    stub.SendObservations(send_bytes_in_chunks(payload, services_pb2.Observation, silent=True), timeout=30)


def test_malformed_observation_gets_a_clear_error_and_the_server_keeps_serving(tmp_path):
    robot = PDVLASimRobot(PDVLASimRobotConfig(sim="so101", realtime=False, stop_when_done=False))
    robot.connect()
    try:
        observation = robot.get_observation()
        features = map_robot_keys_to_lerobot_features(robot)
    finally:
        robot.disconnect()
    server = Server(tmp_path / "server.log", "Jacobi")
    with server, grpc.insecure_channel(f"127.0.0.1:{server.port}") as channel:
        stub = services_pb2_grpc.AsyncInferenceStub(channel)
        stub.Ready(services_pb2.Empty(), timeout=30)
        setup = RemotePolicyConfig("pdvla", str(POLICY), features, actions_per_chunk=5)
        stub.SendPolicyInstructions(services_pb2.PolicySetup(data=pickle.dumps(setup)), timeout=120)

        with pytest.raises(grpc.RpcError) as refused:
            _send(stub, b"not a pickle")
        assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert "not a pickled TimedObservation" in refused.value.details()

        broken = {k: v for k, v in observation.items() if k != "agent_pos_00.pos"}
        broken["front"] = observation["front"][:32]
        _send(stub, pickle.dumps(TimedObservation(time.time(), 1, broken, must_go=True)))
        _wait_for(lambda: "refused observation #1" in server.text(), 30, "refusal in the server log")
        refusal = next(line for line in server.text().splitlines() if "refused observation #1" in line)
        assert "'agent_pos_00.pos' is missing" in refusal and "camera 'front' is (32, 64, 3)" in refusal

        _send(stub, pickle.dumps(TimedObservation(time.time(), 2, observation, must_go=True)))
        chunk = stub.GetActions(services_pb2.Empty(), timeout=60)
        actions = pickle.loads(chunk.data)  # nosec: our own server on loopback
        assert len(actions) == 5 and actions[0].get_timestep() == 3  # from the tick after observation #2's
        assert server.process.poll() is None


class _RunsACommand:
    """A real malicious payload: unpickling it runs ``touch <marker>`` (pickle calls ``os.system``)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


class _StorageThatRunsACommand(_RunsACommand):
    """A tensor storage as torch pickles one (``torch.storage._load_from_bytes``), whose bytes are the payload
    above: torch's own loader reads them with ``weights_only=False``, a second full unpickler."""

    def __reduce__(self):
        return torch.storage._load_from_bytes, (pickle.dumps(_RunsACommand(self.marker)),)


def test_allow_list_unpickler_reads_what_the_pair_sends_and_runs_nothing_else(tmp_path):
    from lerobot.async_inference.helpers import TimedAction

    from pdvla_generate.deploy.payloads import RefusedPayload, safe_loads

    features = {"observation.state": {"dtype": "float32", "shape": (2,), "names": ["a.pos", "b.pos"]}}
    spec = RemotePolicyConfig("pdvla", str(POLICY), features, actions_per_chunk=5)
    observation = TimedObservation(1.5, 3, {"front": np.zeros((4, 4, 3), np.uint8), "a.pos": np.float32(0.5),
                                            "task": "pick"}, must_go=True)  # fmt: skip
    chunk = [TimedAction(1.5, 3 + i, torch.randn(6)) for i in range(5)]
    assert safe_loads(pickle.dumps(spec)) == spec
    back = safe_loads(pickle.dumps(observation))
    assert back.get_timestep() == 3
    assert np.array_equal(back.get_observation()["front"], observation.get_observation()["front"])
    assert all(torch.equal(a.get_action(), b.get_action()) for a, b in zip(safe_loads(pickle.dumps(chunk)), chunk))

    marker = tmp_path / "owned"
    for payload in (_RunsACommand(marker), TimedAction(0.0, 0, _StorageThatRunsACommand(marker))):
        with pytest.raises(pickle.UnpicklingError):
            safe_loads(pickle.dumps(payload))
        assert not marker.exists()
    with pytest.raises(RefusedPayload, match="system"):
        safe_loads(pickle.dumps(_RunsACommand(marker)))
    pickle.loads(pickle.dumps(_RunsACommand(marker)))  # nosec: the negative control, the payload is real
    assert marker.exists()


def test_server_refuses_payloads_that_run_code_and_checkpoints_outside_its_folders(tmp_path):
    """A spec and an observation that would run a command, and a spec naming a checkpoint outside the folders the
    server was started with: each refused with a logged reason, nothing run, and the next good client is served."""
    import shutil

    marker = tmp_path / "owned"
    outside = tmp_path / "elsewhere"
    shutil.copytree(POLICY, outside)
    features = {"observation.state": {"dtype": "float32", "shape": (27,), "names": [f"s{i}" for i in range(27)]}}
    server = Server(tmp_path / "server.log", "AR")
    with server, grpc.insecure_channel(f"127.0.0.1:{server.port}") as channel:
        stub = services_pb2_grpc.AsyncInferenceStub(channel)
        stub.Ready(services_pb2.Empty(), timeout=30)
        specs = [RemotePolicyConfig("pdvla", path, features, actions_per_chunk=5)
                 for path in (str(outside), f"{POLICY}/../../..")]  # fmt: skip
        for bad in [pickle.dumps(_RunsACommand(marker)), *map(pickle.dumps, specs)]:
            with pytest.raises(grpc.RpcError) as refused:
                stub.SendPolicyInstructions(services_pb2.PolicySetup(data=bad), timeout=60)
            assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        with pytest.raises(grpc.RpcError) as refused:
            _send(stub, pickle.dumps(_RunsACommand(marker)))
        assert "refused" in refused.value.details()
        good = RemotePolicyConfig("pdvla", str(POLICY), features, actions_per_chunk=5)
        stub.SendPolicyInstructions(services_pb2.PolicySetup(data=pickle.dumps(good)), timeout=120)
        assert server.process.poll() is None
    log = server.text()
    assert not marker.exists()
    assert "refused a payload naming posix.system" in log and "outside the directories this server loads" in log
    assert "serving PDVLAPolicy with autoregressive decoding" in log


def test_server_with_a_token_refuses_calls_without_it_and_serves_a_client_that_has_it(tmp_path):
    from pdvla_generate.deploy.token import TOKEN_ENV, token_from_env, with_token

    token = "s3cret-token-0123456789"
    env = {**ENV, TOKEN_ENV: token}
    server = Server(tmp_path / "server.log", "AR", env=env)
    with server:
        for sent in (None, "wrong-token-0123456789"):  # no token, then a wrong one: refused before any handler
            with grpc.insecure_channel(f"127.0.0.1:{server.port}") as channel:
                stub = services_pb2_grpc.AsyncInferenceStub(with_token(channel, sent))
                with pytest.raises(grpc.RpcError) as refused:
                    stub.Ready(services_pb2.Empty(), timeout=30)
                assert refused.value.code() == grpc.StatusCode.UNAUTHENTICATED
        record_dir = tmp_path / "run"
        with open(tmp_path / "client.log", "w") as log:  # the client reads the same variable and gets served
            done = subprocess.run(_client(server, record_dir, episode_ticks=10), stdout=log, stderr=subprocess.STDOUT,
                                  env=env, timeout=300, cwd=tmp_path)  # fmt: skip
        assert done.returncode == 0, (tmp_path / "client.log").read_text()[-3000:]
        assert _episodes(record_dir)[0]["ticks"] == 10
        assert server.process.poll() is None
    log = server.text()
    assert log.count("no valid PDVLA_DEPLOY_TOKEN token") == 2 and "calls must carry the token" in log
    with pytest.raises(SystemExit, match="use at least 16"):
        token_from_env({TOKEN_ENV: "short"})
    assert token_from_env({}) is None


def test_observation_problems_names_each_fault():
    features = {"observation.state": {"dtype": "float32", "shape": (2,), "names": ["a.pos", "b.pos"]},
                "observation.images.top": {"dtype": "image", "shape": (4, 4, 3), "names": None}}  # fmt: skip
    good = {"a.pos": 0.0, "b.pos": 1.0, "top": np.zeros((4, 4, 3), np.uint8)}
    assert observation_problems(good, features) == []
    assert observation_problems([1, 2], features) == ["the observation is a list, not a dict of the robot's values"]
    bad = {"a.pos": float("nan"), "top": np.zeros((4, 3, 3), np.uint8)}
    assert observation_problems(bad, features) == [
        "'a.pos' is nan, not a finite number", "'b.pos' is missing",
        "camera 'top' is (4, 3, 3), the robot announced (4, 4, 3)",
    ]  # fmt: skip


def test_deployment_summary_counts_rate_and_stalls():
    episodes = [{"ticks": 100, "stalls": 10, "wall_s": 9.9, "success": True, "frame_age_ms": 80.0},
                {"ticks": 50, "stalls": 0, "wall_s": 4.9, "success": False, "frame_age_ms": 100.0}]  # fmt: skip
    row = summarize(episodes, [0.05, 0.07, 0.2], fps=10)
    assert row["success"] == 0.5 and row["chunks"] == 3
    assert row["achieved_hz"] == pytest.approx(140 / 15.0) and row["stall_fraction"] == pytest.approx(10 / 150)
    assert row["latency_ms_p50"] == pytest.approx(70.0)


def test_deploy_bench_writes_its_records_from_real_runs(tmp_path):
    out, work = tmp_path / "out", tmp_path / "work"
    _run([str(BIN / "pdvla"), "deploy", "bench", "--seeds", "1", "--block", "1", "--episode-ticks", "10",
          "--out", str(out), "--work-dir", str(work)], tmp_path / "bench.log", timeout=600)  # fmt: skip
    report = json.loads((out / "deployment.json").read_text())
    assert [(r["mode"], r["decoder"]) for r in report["summary"]] == [
        ("sync", "AR"), ("sync", "Jacobi"), ("async", "AR"), ("async", "Jacobi")
    ]  # fmt: skip
    for row in report["summary"]:
        assert row["episodes"] == 1 and row["chunks"] >= 1 and 0 < row["achieved_hz"] <= 10.5
    assert all(run["episodes"][0]["ticks"] == 10 for run in report["runs"])
    assert str(tmp_path) not in (out / "deployment.json").read_text()  # no absolute path of this machine
    assert "| async | Jacobi | 1 |" in (out / "deployment.md").read_text()
    assert (out / "deployment_latency.png").stat().st_size > 10_000

    # a cut-off bench resumes from its partial record: nothing to run again, the same report
    args = ["--seeds", "1", "--block", "1", "--out", str(out), "--work-dir", str(work), "--resume"]
    _run([str(BIN / "pdvla"), "deploy", "bench", "--episode-ticks", "10", *args], tmp_path / "resume.log")
    resumed = (tmp_path / "resume.log").read_text()
    assert "4 runs kept" in resumed and "0 to go" in resumed
    assert json.loads((out / "deployment.json").read_text())["runs"] == report["runs"]
    other = subprocess.run([str(BIN / "pdvla"), "deploy", "bench", "--episode-ticks", "12", *args],
                           capture_output=True, text=True, timeout=120)  # fmt: skip
    assert other.returncode != 0 and "other ['episode_ticks']" in other.stderr


def test_deploy_bench_fault_runs_keep_every_record(tmp_path):
    """The bench's fault runs, for real: the server killed and restarted mid-episode, the client (and its robot)
    killed mid-episode and started again with --robot.resume, and the pair through a 50 ms-each-way relay. Each
    ends with every planned seed recorded once, in order, and the fault counted in the records."""
    out, work = tmp_path / "out", tmp_path / "work"
    _run([str(BIN / "pdvla"), "deploy", "bench", "--modes", "", "--faults", "server_restart,client_kill,slow_network",
          "--seeds", "3", "--fault-seeds", "3", "--episode-ticks", "20", "--out", str(out), "--work-dir", str(work),
          "--name", "faults"], tmp_path / "bench.log", timeout=900)  # fmt: skip
    report = json.loads((out / "faults.json").read_text())
    rows = {row["fault"]: row for row in report["faults"]}
    assert set(rows) == {"server_restart", "client_kill", "slow_network"} and report["summary"] == []
    for run in report["runs"]:
        assert [e["seed"] for e in run["episodes"]] == [9000, 9001, 9002]
        assert all(e["ticks"] == 20 for e in run["episodes"])
    # the robot held still while the server was away (these episodes are too short to see it come back: the
    # reconnection itself is test_client_reconnects_after_the_server_restarts_mid_episode)
    assert rows["server_restart"]["stall_fraction"] > 0.2
    assert rows["client_kill"]["episodes_kept"] == 1 and rows["client_kill"]["client_starts"] == 2
    assert rows["slow_network"]["latency_ms_p50"] > 100  # two 50 ms crossings on top of the decoding
    assert "| client_kill | Jacobi | 3/3 |" in (out / "faults.md").read_text()
