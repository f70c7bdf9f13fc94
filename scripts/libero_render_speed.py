"""LIBERO env steps per second: LeRobot's stock ``LiberoEnv`` against ``sim.libero.LiberoTask``, step by step.

Rows: the stock env at LeRobot's default 360 x 360 (two cameras, shadows, 4x multisampling, a 640 x 480
offscreen buffer), the stock env at 64 x 64, and ours (one camera, 64 x 64, shadows and multisampling off,
a buffer of the frame's size), all with soft resets on the same task and init state. Zero actions after
LeRobot's 10 settling steps; the reset time is the soft reset's. Writes
``benchmarks/results/libero_render.{json,md}``.

    .venv-sim/bin/python scripts/libero_render_speed.py
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from pdvla_generate.bench.tables import markdown_rows
from pdvla_generate.io import atomic_write_json, atomic_write_text
from pdvla_generate.machine import machine_info, pin_threads
from pdvla_generate.sim.libero import LiberoTask, lerobot_libero, resolve_libero_tasks


def measure(env: Any, steps: int) -> dict[str, float]:
    env.reset(seed=0)  # builds the sim: not timed
    start = time.perf_counter()
    env.reset(seed=0)
    reset = time.perf_counter() - start
    times = []
    for _ in range(steps):
        start = time.perf_counter()
        env.step(np.zeros(7, np.float32))
        times.append(time.perf_counter() - start)
    env.close()
    return {"steps_per_s": 1.0 / statistics.median(times), "step_ms_median": 1000 * statistics.median(times),
            "soft_reset_s": reset}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="libero_object/0")
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/libero_render.json"))
    args = parser.parse_args()
    threads = pin_threads()
    suite_name, _, task_id = args.task.partition("/")
    suite, (tid,) = resolve_libero_tasks(suite_name, [int(task_id or 0)])
    stock = {"obs_type": "pixels_agent_pos", "hard_reset": False, "task_suite": suite, "task_id": tid,
             "task_suite_name": suite_name}  # fmt: skip
    rows = {
        "stock LiberoEnv, 360 x 360, 2 cameras": lambda: lerobot_libero.LiberoEnv(
            **stock, observation_width=360, observation_height=360
        ),  # --env.type=libero's default size
        "stock LiberoEnv, 64 x 64, 2 cameras": lambda: lerobot_libero.LiberoEnv(
            **stock, observation_width=64, observation_height=64
        ),
        "ours, 64 x 64, agentview, no shadows or multisampling": lambda: LiberoTask(suite, tid, suite_name, 64),
    }
    results = []
    for name, make in tqdm(rows.items(), desc="envs"):
        results.append({"env": name, **measure(make(), args.steps)})
    base = results[0]["steps_per_s"]
    record = {"benchmark": "libero_render", "machine": machine_info(), "torch_threads": threads, "task": args.task,
              "steps": args.steps, "rows": [{**r, "speedup": r["steps_per_s"] / base} for r in results]}  # fmt: skip
    atomic_write_json(args.out, record)
    table = markdown_rows(
        ("env", "steps/s", "step ms (median)", "soft reset s", "vs stock 360"),
        ([r["env"], f"{r['steps_per_s']:.1f}", f"{r['step_ms_median']:.0f}", f"{r['soft_reset_s']:.2f}",
          f"{r['speedup']:.1f}x"] for r in record["rows"]),  # fmt: skip
    )
    atomic_write_text(args.out.with_suffix(".md"), f"# LIBERO env speed ({args.task}, {args.steps} steps)\n\n{table}\n")
    print(table)


if __name__ == "__main__":
    main()
