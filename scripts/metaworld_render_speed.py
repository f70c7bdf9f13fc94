"""Meta-World steps per second: LeRobot's stock env (480 x 480, shadows, 4x multisampling, whatever
``observation_width`` says) against ``sim.metaworld.MetaWorldTask`` at the sizes a small policy reads.

Each variant runs the task's scripted expert for ``--steps`` steps (physics, the expert and one frame a
step), the variants interleaved over ``--rounds`` rounds; the medians go to
``benchmarks/results/metaworld_render.{json,md}``. Run in ``.venv-sim``:

    MUJOCO_GL=egl .venv-sim/bin/python scripts/metaworld_render_speed.py
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
from lerobot.envs.metaworld import MetaworldEnv

from pdvla_generate.bench.tables import markdown_rows
from pdvla_generate.io import atomic_write_json, atomic_write_text
from pdvla_generate.machine import machine_info
from pdvla_generate.sim.metaworld import MetaWorldTask


def steps_per_second(env: MetaworldEnv, steps: int, seed: int) -> float:
    env.reset(seed=seed)
    start = time.perf_counter()
    for _ in range(steps):
        raw = env._env._get_obs()
        env.step(np.clip(env.expert_policy.get_action(raw), -1, 1).astype(np.float32))
    return steps / (time.perf_counter() - start)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="drawer-open-v3")
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/metaworld_render.json"))
    args = p.parse_args()
    variants = {
        "LeRobot MetaworldEnv (480 x 480, shadows, 4x MSAA)": MetaworldEnv(task=args.task, obs_type="pixels_agent_pos"),
        "MetaWorldTask 128 x 128, shadows and MSAA off": MetaWorldTask(args.task, image_size=128, max_steps=10**6),
        "MetaWorldTask 64 x 64, shadows and MSAA off": MetaWorldTask(args.task, image_size=64, max_steps=10**6),
    }
    rates: dict[str, list[float]] = {name: [] for name in variants}
    try:
        for round_ in range(args.rounds):
            for name, env in variants.items():
                rates[name].append(steps_per_second(env, args.steps, seed=round_))
    finally:
        for env in variants.values():
            env.close()
    stock = statistics.median(next(iter(rates.values())))
    rows = [{"variant": n, "steps_per_s": statistics.median(r), "all": r} for n, r in rates.items()]
    report = {"task": args.task, "steps": args.steps, "rounds": args.rounds, "machine": machine_info(), "rows": rows}
    atomic_write_json(args.out, report)
    table = markdown_rows(
        ("env", "steps/s (median)", "vs stock"),
        ([r["variant"], f"{r['steps_per_s']:.1f}", f"{r['steps_per_s'] / stock:.1f}x"] for r in rows),
    )
    atomic_write_text(args.out.with_suffix(".md"), f"# Meta-World steps per second: {args.task}, the expert\n\n{table}")
    print(table)


if __name__ == "__main__":
    main()
