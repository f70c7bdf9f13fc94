"""``lerobot-rollout`` with a latency record: LeRobot's own CLI, run after one probe is attached.

The probe wraps the rollout's inference engine once LeRobot has built it, and times each chunk from
the robot's observation (``PDVLASimRobot.observed_at``) to the chunk's first action: on the call to the
sync engine that decoded a chunk (the policy's queue was empty), or around the RTC thread's
``predict_action_chunk``. It writes ``<robot.record_dir>/rollout.json`` (atomically, every 25 chunks
and at the end). Everything else, arguments included, is ``lerobot-rollout``'s.

The sim robot starts its next episode by itself, and LeRobot's base strategy never hears of it: the
policy would run the rest of the last episode's chunk in the new scene. So when the robot reports a new
episode the probe resets the inference engine first (what LeRobot's episodic strategy does between
episodes), and each episode starts from its own first observation, as in ``pdvla sim eval``.

One fix to LeRobot 0.6.1's RTC queue (:func:`clamp_rtc_delay`): a new chunk skips the actions that ran while it
was decoded, but 0.6.1 skips as many as the decoding took ticks even when fewer ran (none, when the queue
was empty). A chunk that takes longer to decode than it lasts (5 actions at 50 Hz) was then dropped whole,
every time, and the robot never moved. The fix skips only the actions that ran, as LeRobot's later releases do.

Usage: ``pdvla deploy rollout --robot.type=pdvla_sim --robot.record_dir=... --policy.path=...``
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from ..io import atomic_write_json

__all__ = ["LatencyProbe", "clamp_rtc_delay", "main"]


class LatencyProbe:
    def __init__(self, robot: Any, path: Path | None) -> None:
        self.robot, self.path = robot, path
        self.latency_s: list[float] = []
        self.episodes_seen = self._episodes()

    def _episodes(self) -> int:
        return len(getattr(self.robot, "episodes", ()))

    def new_episode(self) -> bool:
        """Whether the robot finished an episode since the last call (a robot that reports none: never)."""
        seen, self.episodes_seen = self.episodes_seen, self._episodes()
        return seen != self.episodes_seen

    def episode_resets(self, get_action: Callable, engine: Any) -> Callable:
        def get_action_reset(obs_frame: Any) -> Any:
            if self.new_episode():
                engine.reset()
            return get_action(obs_frame)

        return get_action_reset

    def _note(self, started_at: float | None) -> None:
        if started_at is None:
            return
        self.latency_s.append(time.perf_counter() - started_at)
        if len(self.latency_s) % 25 == 0:
            self.save()

    def save(self) -> None:
        if self.path is not None:
            atomic_write_json(self.path, {"latency_s": self.latency_s, "chunks": len(self.latency_s)})

    def timed_sync(self, get_action: Callable, policy: Any) -> Callable:
        def get_action_timed(obs_frame: Any) -> Any:
            decodes = getattr(policy, "queue_empty", True)
            started_at = self.robot.observed_at
            action = get_action(obs_frame)
            if decodes:
                self._note(started_at)
            return action

        return get_action_timed

    def timed_chunk(self, predict: Callable) -> Callable:
        def predict_timed(*args: Any, **kwargs: Any) -> Any:
            started_at = self.robot.observed_at
            chunk = predict(*args, **kwargs)
            self._note(started_at)
            return chunk

        return predict_timed

    @classmethod
    def attach(cls, ctx: Any) -> LatencyProbe:
        from lerobot.rollout.inference import SyncInferenceEngine

        robot = ctx.hardware.robot_wrapper.inner
        record_dir = getattr(getattr(robot, "config", None), "record_dir", None)
        probe = cls(robot, None if record_dir is None else Path(record_dir) / "rollout.json")
        engine, policy = ctx.policy.inference, ctx.policy.policy
        if isinstance(engine, SyncInferenceEngine):
            engine.get_action = probe.timed_sync(engine.get_action, policy)
        else:
            policy.predict_action_chunk = probe.timed_chunk(policy.predict_action_chunk)
        engine.get_action = probe.episode_resets(engine.get_action, engine)
        return probe


def clamp_rtc_delay() -> None:
    """Patch LeRobot's RTC ``ActionQueue`` (once) so a merged chunk skips only the actions that ran meanwhile."""
    from lerobot.policies.rtc.action_queue import ActionQueue

    original = ActionQueue._check_and_resolve_delays
    if getattr(original, "pdvla_clamped", False):
        return

    def ran_only(self: Any, real_delay: int, action_index_before_inference: int | None = None) -> int:
        delay = original(self, real_delay, action_index_before_inference)
        if action_index_before_inference is None:
            return delay
        return min(delay, max(0, self.last_index - action_index_before_inference))

    ran_only.pdvla_clamped = True  # type: ignore[attr-defined]
    ActionQueue._check_and_resolve_delays = ran_only


def main(argv: Sequence[str] | None = None) -> None:
    from lerobot.scripts import lerobot_rollout
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    clamp_rtc_delay()
    probes: list[LatencyProbe] = []
    build = lerobot_rollout.build_rollout_context

    def build_with_probe(*args: Any, **kwargs: Any) -> Any:
        ctx = build(*args, **kwargs)
        probes.append(LatencyProbe.attach(ctx))
        return ctx

    lerobot_rollout.build_rollout_context = build_with_probe
    sys.argv = ["lerobot-rollout", *(sys.argv[1:] if argv is None else argv)]
    try:
        lerobot_rollout.rollout()
    finally:
        lerobot_rollout.build_rollout_context = build
        for probe in probes:
            probe.save()


if __name__ == "__main__":
    main()
