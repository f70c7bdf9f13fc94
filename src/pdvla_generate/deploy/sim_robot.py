"""A LeRobot ``Robot`` whose hardware is one of our MuJoCo tasks, paced by the wall clock.

The observation is a flat dict, as LeRobot robots give it: one float per state value (named ``*.pos``,
the suffix LeRobot's tools keep) and the camera as an ``(H, W, 3)`` uint8 array. LeRobot concatenates
the floats into ``observation.state``; the agent's state comes first and the task state (block, goal)
after it, the order the pdvla policies read them in (``PDVLAPolicy`` splits nothing: it concatenates
``observation.state`` and ``observation.environment_state`` itself).

Time: in ``realtime`` mode, tick ``k`` of the control clock spans ``[t0 + k/fps, t0 + (k + 1)/fps)``. An
action sent during a tick is applied at that tick (or, when it comes early, at the start of the next
free one); a tick whose end passes without an action is stepped with the hold action and counted as a
stall. The clock starts at the first action, so loading the policy is not counted.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import time
from typing import Any

import numpy as np
from lerobot.robots.robot import Robot

from ..io import atomic_write_json
from .camera import SimCamera
from .config_sim_robot import PDVLASimRobotConfig
from .sim_specs import SIM_SPECS

__all__ = ["PDVLASimRobot"]


class PDVLASimRobot(Robot):
    config_class = PDVLASimRobotConfig
    name = "pdvla_sim"

    def __init__(self, config: PDVLASimRobotConfig) -> None:
        super().__init__(config)
        self.config = config
        self.spec = SIM_SPECS[config.sim]()
        self.env: Any = None
        self.episodes: list[dict[str, Any]] = []
        self.done = False
        self._obs: dict[str, Any] | None = None
        self._last = np.zeros(len(self.spec.action_names))
        self._t0: float | None = None
        self._tick = 0  # ticks since the clock started
        self._episode: dict[str, Any] = {}
        self.camera: SimCamera | None = None
        self._since = 0  # observations wait for the frame of this camera request (a new episode's first state)
        self.observed_at: float | None = None

    # --- LeRobot's Robot interface -------------------------------------------------------------

    @property
    def observation_features(self) -> dict[str, Any]:
        features: dict[str, Any] = dict.fromkeys(self.spec.state_names, float)
        features[self.spec.camera] = (*self.spec.image_shape, 3)
        return features

    @property
    def action_features(self) -> dict[str, type]:
        return dict.fromkeys(self.spec.action_names, float)

    @property
    def is_connected(self) -> bool:
        return self.env is not None

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        """A simulated arm has no offsets to measure."""

    def configure(self) -> None:
        """Nothing to set up beyond ``connect``."""

    def connect(self, calibrate: bool = True) -> None:
        if self.env is None:
            self.episodes = self._recorded_episodes() if self.config.resume else []
            self.env = self.spec.make_env()
            use_process = self.config.realtime if self.config.camera_process is None else self.config.camera_process
            self.camera = SimCamera(self.config.sim) if use_process else None
            self._reset()

    def disconnect(self) -> None:
        if self.camera is not None:
            self.camera.close()
            self.camera = None
        if self.env is not None:
            self.env.close()
            self.env = None

    def get_observation(self) -> dict[str, Any]:
        self._require_connected()
        self.observed_at = time.perf_counter()  # when the observation was asked for: latencies start here
        self._hold_missed_ticks()
        if self.camera is not None:
            image, age = self.camera.latest(since=self._since)
            if not self.done:  # once done, the last episode is recorded and closed
                self._episode["frame_age_s"].append(age)
        else:
            if "pixels" not in self._obs:  # the last step skipped the camera; render now, once
                self._obs = self.env.observe(render=True)
            image = self._obs["pixels"][self.spec.camera]
        state = np.concatenate([self._obs["agent_pos"], self._obs["environment_state"]])
        observation: dict[str, Any] = {name: float(v) for name, v in zip(self.spec.state_names, state)}
        observation[self.spec.camera] = image
        return observation

    def send_action(self, action: dict[str, Any]) -> dict[str, Any]:
        self._require_connected()
        if self.done:  # the planned episodes are over: later commands (a return-to-rest move) are ignored
            return action
        missing = [name for name in self.spec.action_names if name not in action]
        if missing:
            raise ValueError(f"{self.name} action lacks {missing}; it takes {list(self.spec.action_names)}")
        vector = np.array([float(action[name]) for name in self.spec.action_names])
        if self._t0 is None:
            self._t0 = time.perf_counter()
        self._hold_missed_ticks()
        if self.done:  # the held ticks ended the last episode
            return action
        if self.config.realtime:  # never ahead of the wall clock: an early action waits for its tick
            wait = self._t0 + self._tick / self.spec.fps - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
        self._step(vector, stall=False)
        return action

    # --- the simulation --------------------------------------------------------------------------

    @property
    def seed(self) -> int:
        return self.config.seed + len(self.episodes)

    def _recorded_episodes(self) -> list[dict[str, Any]]:
        """The episodes a killed run finished (``resume``): the next one starts at the seed after them."""
        path = None if self.config.record_dir is None else self.config.record_dir / "episodes.json"
        if path is None or not path.exists():
            return []
        record = json.loads(path.read_text())
        first = record["episodes"][0]["seed"] if record["episodes"] else self.config.seed
        if record.get("sim") != self.config.sim or first != self.config.seed:
            raise ValueError(f"--robot.resume: {path} holds episodes of sim {record.get('sim')!r} from seed "
                             f"{first}, not {self.config.sim!r} from {self.config.seed}; give another "
                             "--robot.record_dir")  # fmt: skip
        if self.config.episodes and len(record["episodes"]) >= self.config.episodes:
            self.done = True
        return list(record["episodes"])

    def _require_connected(self) -> None:
        if self.env is None:
            raise ConnectionError(f"{self} is not connected; call connect() first")

    def _reset(self) -> None:
        self._obs, _ = self.env.reset(seed=self.seed)
        self._episode = {"seed": self.seed, "success": False, "ticks": 0, "stalls": 0, "frame_age_s": []}
        self._digest = hashlib.sha256()
        if self.camera is not None:
            self._since = self.camera.capture(self.env.scene_state())

    def _hold_missed_ticks(self) -> None:
        if not self.config.realtime or self._t0 is None:
            return
        while not self.done and time.perf_counter() >= self._t0 + (self._tick + 1) / self.spec.fps:
            self._step(self.spec.hold(self._last), stall=True)

    def _step(self, vector: np.ndarray, stall: bool) -> None:
        if not self._episode["ticks"]:
            self._episode["start"] = time.time()
        self._obs, _, terminated, truncated, info = self.env.step(vector.astype(np.float32), render=False)
        if self.camera is not None:
            request = self.camera.capture(self.env.scene_state())
            self._since = request if self.config.fresh_frames else self._since
        self._last = vector
        self._digest.update(vector.astype(np.float64).tobytes())
        self._tick += 1
        episode = self._episode
        episode["ticks"] += 1
        truncated = truncated or episode["ticks"] == self.config.episode_ticks
        episode["stalls"] += int(stall)
        episode["success"] = episode["success"] or bool(info["is_success"])
        if terminated or truncated:
            self._finish_episode()

    def _finish_episode(self) -> None:
        episode = self._episode
        episode["wall_s"] = time.time() - episode.pop("start")
        ages = episode.pop("frame_age_s")
        episode["frame_age_ms"] = round(1000 * float(np.median(ages)), 1) if ages else None
        episode["action_digest"] = self._digest.hexdigest()[:16]
        self.episodes.append(episode)
        if self.config.record_dir is not None:
            record = {"robot": self.name, "sim": self.config.sim, "fps": self.spec.fps,
                      "realtime": self.config.realtime, "episodes": self.episodes}
            atomic_write_json(self.config.record_dir / "episodes.json", record)
        if self.config.episodes and len(self.episodes) >= self.config.episodes:
            self.done = True
            if self.config.stop_when_done:
                os.kill(os.getpid(), signal.SIGINT)  # what a user's Ctrl-C does: both LeRobot tools stop cleanly
            return
        self._reset()
