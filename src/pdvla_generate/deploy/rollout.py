"""``lerobot-rollout`` with a latency record: LeRobot's own CLI, run after one probe is attached.

The probe wraps the rollout's inference engine once LeRobot has built it, and times each chunk from
the robot's observation (``PDVLASimRobot.observed_at``) to the chunk's first action: on the call to the
sync engine that decoded a chunk (the policy's queue was empty), or around the RTC thread's
``predict_action_chunk``. It writes ``<robot.record_dir>/rollout.json`` (atomically, every 25 chunks
and at the end). Everything else, arguments included, is ``lerobot-rollout``'s.

Usage: ``pdvla deploy rollout --robot.type=pdvla_sim --robot.record_dir=... --policy.path=...``
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from ..io import atomic_write_json

__all__ = ["LatencyProbe", "main"]


class LatencyProbe:
    def __init__(self, robot: Any, path: Path | None) -> None:
        self.robot, self.path = robot, path
        self.latency_s: list[float] = []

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
        return probe


def main(argv: Sequence[str] | None = None) -> None:
    from lerobot.scripts import lerobot_rollout
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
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
