"""The sim robot's camera, in its own process: it renders the newest state it was sent, as a real
camera's capture thread delivers its newest frame.

On a CPU without a GPU, MuJoCo renders the SO-101 scene in ~90 ms (ALOHA's in ~25 ms) and holds the GIL
meanwhile, so rendering inside the control loop caps a 10 Hz robot below its rate whatever the policy
does. A real robot's camera runs beside the control loop (LeRobot's ``async_read``); this one does too,
in a process with its own copy of the env, to which the robot sends the scene's positions after every
step. ``latest(since)`` returns the newest finished frame (waiting for the frame of request ``since``
if it is not rendered yet) and the time since its state was sent: the frame's age.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from typing import Any

import numpy as np

__all__ = ["SimCamera"]


def _serve(sim: str, pipe: Any) -> None:
    os.environ.setdefault("LP_NUM_THREADS", "1")  # Mesa's CPU rasteriser: leave the other core to the policy
    from .sim_specs import SIM_SPECS

    env = SIM_SPECS[sim]().make_env()
    env.reset(seed=0)
    while True:
        message = pipe.recv()
        while pipe.poll():  # a camera shows the present: skip states that a newer one replaced
            message = pipe.recv()
        if message is None:
            break
        request, state = message
        pipe.send((request, env.render_scene(state)))
    env.close()


class SimCamera:
    """``capture(state)`` after every step (never blocks); ``latest(since)`` for the newest frame."""

    def __init__(self, sim: str) -> None:
        context = mp.get_context("spawn")  # no fork of EGL or torch state
        self._pipe, child = context.Pipe()
        self._process = context.Process(target=_serve, args=(sim, child), daemon=True, name=f"pdvla-camera-{sim}")
        self._process.start()
        self._request = 0
        self._sent: dict[int, float] = {}  # request -> when its state was captured
        self._frame: tuple[int, np.ndarray] | None = None

    def capture(self, state: np.ndarray) -> int:
        self._request += 1
        self._sent[self._request] = time.perf_counter()
        self._pipe.send((self._request, state))
        return self._request

    def latest(self, since: int = 0, timeout_s: float = 30.0) -> tuple[np.ndarray, float]:
        """The newest frame, waiting for one of a state captured at or after request ``since``; and the
        age (s) of the state it shows."""
        deadline = time.perf_counter() + timeout_s
        while self._pipe.poll() or self._frame is None or self._frame[0] < since:
            if not self._process.is_alive():
                raise RuntimeError(f"the sim camera process exited (code {self._process.exitcode})")
            if not self._pipe.poll(max(0.0, deadline - time.perf_counter())):
                raise TimeoutError(f"the sim camera gave no frame in {timeout_s:.0f} s")
            self._frame = self._pipe.recv()
        request, image = self._frame
        for old in [r for r in self._sent if r < request]:
            del self._sent[old]
        return image, time.perf_counter() - self._sent[request]

    def close(self) -> None:
        if self._process.is_alive():
            try:
                self._pipe.send(None)
            except (BrokenPipeError, OSError):
                pass
            self._process.join(timeout=5)
        if self._process.is_alive():
            self._process.terminate()
