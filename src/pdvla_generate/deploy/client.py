"""LeRobot's async robot client, with a record of its latency and a way back after a server restart.

The control loop, the observation streaming and the action queue are LeRobot's ``RobotClient``. This subclass
changes what happens when the server goes away: the stock client keeps calling a server that, once restarted,
has no policy loaded. Here the action thread notices the failure, says so, lets the queue run dry (the robot
then holds still: a stall, on the sim robot) and re-sends its policy instructions once the server answers
again, for up to ``reconnect_timeout_s``; past that it stops the robot and exits with an error. Two defaults
differ from LeRobot's: overlapping chunks are joined by ``latest_only`` (the newest chunk, planned from the
newest observation, replaces the queued actions; LeRobot's ``weighted_average`` mixes two plans made from
different frames), and when the robot reports a new episode (the sim robot does) the queue is emptied and
chunks decoded from the last episode's observations are dropped, so an episode starts from its own first
observation. Each received chunk's latency (the observation's capture to the chunk's arrival, both on this
machine's clock) goes to ``record_dir/client.json``, rewritten atomically after each chunk. Action chunks are
unpickled by the allow-list of :mod:`.payloads`, so a server cannot run code on the robot's side. With
``PDVLA_DEPLOY_TOKEN`` set, every call carries that shared secret (:mod:`.token`).

Usage: ``pdvla deploy client --robot.type=pdvla_sim --policy_type=pdvla --pretrained_name_or_path=...``
(every ``RobotClientConfig`` argument, plus ``--record_dir`` and ``--reconnect_timeout_s``).
"""

from __future__ import annotations

import json
import logging
import pickle  # nosec: only to send this client's own policy spec
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lerobot.async_inference.configs import RobotClientConfig
from lerobot.async_inference.robot_client import RobotClient

from ..io import atomic_write_json
from .payloads import safe_loads
from .token import token_from_env, with_token

__all__ = ["PDVLAClientConfig", "RecordingClient", "main"]


@dataclass
class PDVLAClientConfig(RobotClientConfig):
    aggregate_fn_name: str = "latest_only"  # LeRobot's default: weighted_average
    record_dir: Path | None = None
    reconnect_timeout_s: float = 60.0


class RecordingClient(RobotClient):
    def __init__(self, config: PDVLAClientConfig) -> None:
        from lerobot.transport import services_pb2_grpc

        super().__init__(config)
        self.channel = with_token(self.channel, token_from_env())  # PDVLA_DEPLOY_TOKEN, when the server wants one
        self.stub = services_pb2_grpc.AsyncInferenceStub(self.channel)
        self.record: dict[str, Any] = {"latency_s": [], "chunks": 0, "outages": [], "gave_up": False,
                                       "stale_chunks": 0, "starts": 1}  # fmt: skip
        earlier = None if config.record_dir is None else Path(config.record_dir) / "client.json"
        if getattr(config.robot, "resume", False) and earlier is not None and earlier.exists():
            self.record = {**self.record, **json.loads(earlier.read_text())}  # a killed client's record goes on
            self.record["starts"] += 1
        self._record_lock = threading.Lock()
        self._episodes_seen = len(getattr(self.robot, "episodes", ()))
        self._episode_started = 0.0  # time.time(): chunks from observations before it are the last episode's

    def _start_of_episode(self) -> None:
        """A new episode on the robot: no action planned for the last one may run in it."""
        episodes = len(getattr(self.robot, "episodes", ()))
        if episodes == self._episodes_seen:
            return
        self._episodes_seen, self._episode_started = episodes, time.time()
        with self.action_queue_lock:
            self.action_queue = type(self.action_queue)()
        self.must_go.set()

    def save(self) -> None:
        if self.config.record_dir is not None:
            with self._record_lock:
                atomic_write_json(Path(self.config.record_dir) / "client.json", self.record)

    def _reconnect(self, error: Exception) -> bool:
        """Back to a serving server after ``error``; False (robot stopped) past the timeout."""
        import grpc

        started = time.perf_counter()
        self.logger.error(f"policy server unreachable ({getattr(error, 'code', lambda: error)()}); "
                          "the robot holds still while this client reconnects")
        while self.running and time.perf_counter() - started < self.config.reconnect_timeout_s:
            time.sleep(0.5)
            try:
                self.stub.Ready(self._empty(), timeout=2)
                self.stub.SendPolicyInstructions(self._policy_setup(), timeout=120)
            except grpc.RpcError:
                continue
            self.shutdown_event.clear()
            self.must_go.set()
            outage = time.perf_counter() - started
            self.record["outages"].append(round(outage, 3))
            self.logger.info(f"reconnected to the policy server after {outage:.1f} s; the policy is reloaded")
            return True
        if self.running:
            self.record["gave_up"] = True
            self.logger.error(f"no policy server for {self.config.reconnect_timeout_s:.0f} s: stopping the robot")
            self.shutdown_event.set()
        return False

    @staticmethod
    def _empty() -> Any:
        from lerobot.transport import services_pb2

        return services_pb2.Empty()

    def _policy_setup(self) -> Any:
        from lerobot.transport import services_pb2

        return services_pb2.PolicySetup(data=pickle.dumps(self.policy_config))

    def control_loop_observation(self, task: str, verbose: bool = False) -> Any:
        """LeRobot's, after checking that the robot still has episodes to run: the sim robot's own stop
        (SIGINT to its process) was once seen lost in a 50-seed bench, the client then running on for
        minutes (the cause was not pinned down), so the client does not rely on it."""
        if getattr(self.robot, "done", False):
            self.logger.info("the robot finished its episodes: stopping")
            self.shutdown_event.set()
            return None
        return super().control_loop_observation(task, verbose)

    def control_loop_action(self, verbose: bool = False) -> Any:
        """LeRobot's, then a look at whether that action ended the robot's episode."""
        performed = super().control_loop_action(verbose)
        self._start_of_episode()
        return performed

    def receive_actions(self, verbose: bool = False) -> None:
        """LeRobot's action thread, plus the latency record and the reconnection."""
        import grpc

        self.start_barrier.wait()
        while self.running:
            try:
                chunk = self.stub.GetActions(self._empty())
            except grpc.RpcError as error:
                if not self.running or not self._reconnect(error):
                    break
                continue
            if not chunk.data:
                continue  # the server had no new observation in its queue timeout
            arrived = time.time()
            try:
                timed_actions = safe_loads(chunk.data)
            except pickle.UnpicklingError as error:  # a chunk naming anything but tensors and TimedActions
                self.logger.error(f"refused an action chunk from the server: {error}; the robot holds still")
                continue
            if not timed_actions:
                continue
            if timed_actions[0].get_timestamp() < self._episode_started:  # decoded from the last episode
                self.record["stale_chunks"] += 1
                continue
            self.action_chunk_size = max(self.action_chunk_size, len(timed_actions))
            self._aggregate_action_queues(timed_actions, self.config.aggregate_fn)
            self.must_go.set()
            with self._record_lock:
                self.record["latency_s"].append(arrived - timed_actions[0].get_timestamp())
                self.record["chunks"] += 1
            self.save()  # every chunk: a killed client loses none of its record


def run(config: PDVLAClientConfig) -> int:
    client = RecordingClient(config)
    if not client.start():
        client.robot.disconnect()
        raise ConnectionError(f"no policy server answered at {config.server_address}; start one with "
                              "`pdvla deploy serve` (it binds 127.0.0.1:8080 by default)")
    receiver = threading.Thread(target=client.receive_actions, daemon=True)
    receiver.start()
    try:
        client.control_loop(task=config.task)
    except KeyboardInterrupt:
        client.logger.info("stopping (interrupted, or the robot finished its episodes)")
    finally:
        client.stop()
        receiver.join(timeout=10)
        client.save()
    return 1 if client.record["gave_up"] else 0


def main(argv: Sequence[str] | None = None) -> int:
    import draccus
    from lerobot.utils.import_utils import register_third_party_plugins

    logging.basicConfig(level=logging.INFO)
    register_third_party_plugins()
    config = draccus.parse(PDVLAClientConfig, args=list(sys.argv[1:] if argv is None else argv))
    return run(config)


if __name__ == "__main__":
    sys.exit(main())
