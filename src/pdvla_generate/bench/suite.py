"""``pdvla bench suite``: a standard multi-task suite scored by ``lerobot-eval`` itself, AR against Jacobi.

Every (task, setting) is one run of the ``lerobot-eval`` command (LeRobot's env factory, vectorised envs,
rollout loop and scoring; our policy through its plugin), with ``--policy.call_log_path`` so the policy
writes every chunk it decodes. The settings of a task run back to back in rotated order, on the same
seeds; a setting's episode has AR's actions when every chunk's tokens, call by call, equal AR's.
Results are written after every task, so an interrupted run keeps what it measured, and ``--append`` adds
the tasks of a later run to the same record (a suite measured in parts). ``--jobs 2`` runs two
tasks side by side, each ``lerobot-eval`` on one core (torch and Mesa's software renderer one thread each):
for suites whose simulator costs more than the policy (LIBERO).

Per (task, setting): success (LeRobot's ``pc_success``), the chunk latency (the policy's own compute:
prefill, decoding, detokenising), Hz (actions per second of that compute: ``n_action_steps`` per
chunk, the paper's measure), forward passes per chunk, tokens fixed per pass, and per episode whether
the actions are AR's.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from ..io import atomic_save_figure, atomic_write_json, atomic_write_text
from ..machine import machine_info
from ..policies import display_path
from .batches import batch_sizes
from .tables import markdown_rows, wilson_interval

__all__ = [
    "SETTINGS", "episode_chunks", "expand_tasks", "main", "read_call_log", "same_episodes", "settings_for",
    "task_options",
]  # fmt: skip

SETTINGS: dict[str, list[str]] = {
    "ar": ["--policy.decoding=autoregressive"],
    "jacobi": ["--policy.decoding=jacobi", "--policy.init=random", "--policy.refine=none"],  # the paper's
    "jacobi_best": ["--policy.decoding=jacobi", "--policy.init=warm_start", "--policy.refine=ngram"],
    "jacobi_auto": ["--policy.decoding=jacobi", "--policy.horizon_auto=true"],  # batches: windows by measured cost
}


def settings_for(names: Sequence[str], horizons: Sequence[int] = ()) -> dict[str, list[str]]:
    """The named settings (AR first: the reference) plus Jacobi with random init at each horizon."""
    unknown = [n for n in names if n not in SETTINGS]
    if unknown:
        raise ValueError(f"unknown settings {unknown}: use {', '.join(SETTINGS)} (and --horizons for Jacobi at n)")
    chosen = {"ar": SETTINGS["ar"], **{n: SETTINGS[n] for n in names}}
    for n in horizons:
        chosen[f"jacobi_h{n}"] = [*SETTINGS["jacobi"], f"--policy.horizon={n}"]
    return chosen


def read_call_log(path: str | Path) -> list[list[dict[str, Any]]]:
    """The chunks of a ``call_log_path`` file, one list per rollout (a ``reset`` line starts one)."""
    rollouts: list[list[dict[str, Any]]] = [[]]
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        entry = json.loads(line)
        if entry["event"] == "reset":
            rollouts.append([])
        else:
            rollouts[-1].append(entry)
    return [r for r in rollouts if r]


def episode_chunks(rollouts: Sequence[Sequence[dict[str, Any]]]) -> list[list[list[int]]]:
    """Each episode's chunk tokens in order: rollout ``r`` of ``B`` envs holds episodes ``r*B .. r*B+B-1``."""
    episodes: list[list[list[int]]] = []
    for chunks in rollouts:
        rows = len(chunks[0]["token_ids"])
        episodes += [[chunk["token_ids"][row] for chunk in chunks] for row in range(rows)]
    return episodes


def same_episodes(reference: Sequence[Sequence[list[int]]], other: Sequence[Sequence[list[int]]]) -> list[bool]:
    """Per episode, whether ``other`` decoded AR's tokens. A vector env keeps stepping (and the policy keeps
    decoding) until its last env is done, so rollouts may differ in length after an episode ended: the
    calls both made are compared, and a missing episode counts as different."""
    flags = []
    for index, ref in enumerate(reference):
        got = other[index] if index < len(other) else []
        length = min(len(ref), len(got))
        flags.append(length > 0 and list(ref[:length]) == list(got[:length]))
    return flags


def _lerobot_eval(
    policy: Path, env_type: str, task: str, options: Sequence[str], episodes: int, batch: int, seed: int,
    work: Path, extra: Sequence[str], threads: int, single_core: bool = False,
) -> tuple[dict[str, Any], list[list[dict[str, Any]]], float]:  # fmt: skip
    """One ``lerobot-eval`` run: its ``eval_info.json``, the policy's call log by rollout, the wall time.
    ``single_core`` (runs side by side) also keeps Mesa's software renderer to one thread."""
    log = work / "calls.jsonl"
    command = [
        str(Path(sys.executable).with_name("lerobot-eval")), f"--policy.path={policy}", "--policy.device=cpu",
        f"--env.type={env_type}", *task_options(task), f"--eval.n_episodes={episodes}", f"--eval.batch_size={batch}",
        "--eval.use_async_envs=false", f"--seed={seed}", f"--output_dir={work / 'eval'}",
        f"--policy.call_log_path={log}", *options, *extra,
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads), "HF_HUB_OFFLINE": "1"}
    env.setdefault("MUJOCO_GL", "egl")
    if single_core:
        env["LP_NUM_THREADS"] = "1"
    start = time.perf_counter()
    done = subprocess.run(command, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise RuntimeError(f"lerobot-eval failed ({' '.join(command)}):\n{done.stdout[-2000:]}{done.stderr[-4000:]}")
    info = json.loads((work / "eval" / "eval_info.json").read_text(encoding="utf-8"))
    return info, read_call_log(log), wall


def task_options(task: str) -> list[str]:
    """lerobot-eval's task flags: ``--env.task=reach-v3``, or for a LIBERO ``suite/id`` the suite and its task id."""
    suite, _, task_id = task.partition("/")
    return [f"--env.task={suite}", f"--env.task_ids=[{task_id}]"] if task_id else [f"--env.task={task}"]


def expand_tasks(env_type: str, spec: str) -> list[str]:
    """The tasks a ``--tasks`` value names: Meta-World names or groups, a LIBERO suite (``suite/id`` each)."""
    if env_type.startswith("metaworld"):
        from ..sim.metaworld import resolve_tasks

        return resolve_tasks(spec)
    if env_type.startswith("libero"):
        from ..sim.libero import parse_tasks, resolve_libero_tasks

        suite, ids = parse_tasks(spec)
        return [f"{suite}/{t}" for t in resolve_libero_tasks(suite, ids)[1]]
    return [t for t in spec.split(",") if t.strip()]


def _episode_successes(info: dict[str, Any]) -> list[bool]:
    """Each episode's success from ``eval_info.json`` (one task per run: its ``TaskMetrics``)."""
    (task,) = info["per_task"]
    return [bool(flag) for flag in task["metrics"]["successes"]]


def _record(task: str, setting: str, info: dict, rollouts: list, wall: float, n_action_steps: int) -> dict[str, Any]:
    chunks = [c for r in rollouts for c in r]
    compute = [c["prefill_time_s"] + c["decode_time_s"] + c["detokenize_time_s"] for c in chunks]
    passes = [c["forward_passes"] for c in chunks]
    successes = _episode_successes(info)
    low, high = wilson_interval(sum(successes), len(successes))
    return {
        "task": task,
        "setting": setting,
        "episodes": len(successes),
        "success": sum(successes) / len(successes),
        "success_ci95": [low, high],
        "episode_success": successes,
        "chunks": len(chunks),
        "batch_size": chunks[0]["batch_size"],
        "tokens_per_chunk": chunks[0]["new_tokens"],
        "chunk_latency_ms": 1000 * statistics.median(compute),
        "hz": n_action_steps / statistics.mean(compute),
        "passes_per_chunk": statistics.mean(passes),
        "tokens_per_pass": chunks[0]["new_tokens"] / statistics.mean(passes),
        "fixed_tokens_per_chunk": statistics.mean(c["fixed_tokens"] for c in chunks),  # the paper's count
        "eval_wall_s": wall,
    }


def previous_records(args: argparse.Namespace, settings: dict[str, list[str]], tasks: Sequence[str]) -> list[dict]:
    """With ``--append``, the records already in ``--out`` for other tasks, once the runs are shown comparable.

    A record measured with another policy, env, episode count, seed or set of settings would pool into a
    table that mixes two experiments, so that is an error naming the field; the tasks being run again are
    dropped (the new run replaces them).
    """
    if not args.append or not args.out.is_file():
        return []
    old = json.loads(args.out.read_text(encoding="utf-8"))
    new = {"policy": display_path(args.policy), "env": args.env, "episodes_per_task": args.episodes, "seed": args.seed,
           "lerobot_args": list(args.lerobot_arg)}  # fmt: skip
    for key, value in new.items():
        if old.get(key) != value:
            raise ValueError(f"--append: {args.out} was measured with {key}={old.get(key)!r}, this run has "
                             f"{value!r}; give another --out or the same {key}")  # fmt: skip
    kept = [r for r in old["records"] if r["task"] not in tasks]
    have = {r["setting"] for r in kept}
    if kept and have != set(settings):
        raise ValueError(f"--append: {args.out} holds settings {sorted(have)}, this run {sorted(settings)}; "
                         "give the same --settings and --horizons")  # fmt: skip
    return kept


def run(
    args: argparse.Namespace, settings: dict[str, list[str]], tasks: Sequence[str], records: list[dict] | None = None
) -> list[dict[str, Any]]:
    """Every task, every setting (rotated per task), each through one ``lerobot-eval``; written as it goes.

    ``records`` are earlier tasks' (``--append``): they stay first, in their order.
    """
    records = list(records or [])
    task_order = {task: i for i, task in enumerate(dict.fromkeys([r["task"] for r in records] + list(tasks)))}
    config = json.loads((args.policy / "config.json").read_text(encoding="utf-8"))
    names = list(settings)
    bar = tqdm(total=len(tasks) * len(names) * len(args.batch_sizes), desc="lerobot-eval", disable=args.no_progress)
    lock = threading.Lock()

    def one_task(batch: int, index: int, task: str) -> None:
        order = names[index % len(names) :] + names[: index % len(names)]
        tokens: dict[str, list[list[list[int]]]] = {}
        found: dict[str, dict[str, Any]] = {}
        for name in order:
            with tempfile.TemporaryDirectory(prefix="pdvla_suite_") as work:
                info, rollouts, wall = _lerobot_eval(
                    args.policy, args.env, task, settings[name], args.episodes, batch, args.seed, Path(work),
                    args.lerobot_arg, args.threads, single_core=args.jobs > 1,
                )  # fmt: skip
            found[name] = _record(task, name, info, rollouts, wall, config["n_action_steps"])
            tokens[name] = episode_chunks(rollouts)
            with lock:
                bar.set_postfix(batch=batch, task=task, setting=name)
                bar.update()
        with lock:
            for name in names:
                same = same_episodes(tokens["ar"], tokens[name])
                records.append({**found[name], "same_actions_as_ar": same, "all_same_as_ar": all(same)})
            records.sort(key=lambda r: (r["batch_size"], task_order[r["task"]], names.index(r["setting"])))
            write(args, records)

    for batch in args.batch_sizes:  # --jobs tasks at a time, each task's settings back to back
        with ThreadPoolExecutor(max_workers=args.jobs) as pool:
            for done in [pool.submit(one_task, batch, i, task) for i, task in enumerate(tasks)]:
                done.result()
    bar.close()
    return records


def overall(records: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (batch, setting), every task pooled: success with its interval, mean Hz and passes."""
    rows = []
    keys = dict.fromkeys((r["batch_size"], r["setting"]) for r in records)
    for batch, setting in keys:
        group = [r for r in records if r["batch_size"] == batch and r["setting"] == setting]
        wins = sum(sum(r["episode_success"]) for r in group)
        episodes = sum(r["episodes"] for r in group)
        same = [flag for r in group for flag in r["same_actions_as_ar"]]
        rows.append(
            {
                "batch_size": batch,
                "setting": setting,
                "tasks": len(group),
                "episodes": episodes,
                "success": wins / episodes,
                "success_ci95": list(wilson_interval(wins, episodes)),
                "hz": statistics.mean(r["hz"] for r in group),
                "chunk_latency_ms": statistics.median(r["chunk_latency_ms"] for r in group),
                "passes_per_chunk": statistics.mean(r["passes_per_chunk"] for r in group),
                "fixed_tokens_per_chunk": statistics.mean(r.get("fixed_tokens_per_chunk", 0.0) for r in group),
                "episodes_with_ar_actions": f"{sum(same)}/{len(same)}",
            }
        )
    return rows


def markdown(records: Sequence[dict[str, Any]]) -> str:
    per_task = markdown_rows(
        ("batch", "task", "setting", "success", "chunk ms", "Hz", "passes/chunk", "tokens/pass", "AR's actions"),
        (
            [str(r["batch_size"]), r["task"], r["setting"], f"{r['success']:.2f}", f"{r['chunk_latency_ms']:.1f}"]
            + [f"{r['hz']:.0f}", f"{r['passes_per_chunk']:.2f}", f"{r['tokens_per_pass']:.2f}"]
            + [f"{sum(r['same_actions_as_ar'])}/{r['episodes']}"]
            for r in records
        ),
    )
    pooled = markdown_rows(
        ("batch", "setting", "episodes", "success [95% CI]", "chunk ms", "Hz", "passes/chunk", "fixed tokens",
         "AR's actions"),
        (
            [str(r["batch_size"]), r["setting"], str(r["episodes"])]
            + [f"{r['success']:.2f} [{r['success_ci95'][0]:.2f}, {r['success_ci95'][1]:.2f}]"]
            + [f"{r['chunk_latency_ms']:.1f}", f"{r['hz']:.0f}", f"{r['passes_per_chunk']:.2f}"]
            + [f"{r['fixed_tokens_per_chunk']:.2f}"]
            + [r["episodes_with_ar_actions"]]
            for r in overall(records)
        ),
    )
    return f"## All tasks\n\n{pooled}\n## Per task\n\n{per_task}"


def plot(records: Sequence[dict[str, Any]], path: Path) -> Path:
    """Success and passes per chunk per task, one bar per setting (batch size 1, or the smallest run)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    batch = min(r["batch_size"] for r in records)
    rows = [r for r in records if r["batch_size"] == batch]
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    settings = list(dict.fromkeys(r["setting"] for r in rows))
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(max(8, 1.1 * len(tasks)), 7), sharex=True)
    x, width = np.arange(len(tasks)), 0.8 / len(settings)
    for i, setting in enumerate(settings):
        by_task = {r["task"]: r for r in rows if r["setting"] == setting}
        offsets = x + (i - (len(settings) - 1) / 2) * width
        top.bar(offsets, [by_task[t]["success"] if t in by_task else 0 for t in tasks], width, label=setting)
        bottom.bar(offsets, [by_task[t]["passes_per_chunk"] if t in by_task else 0 for t in tasks], width)
    top.set_ylabel("success rate")
    top.set_ylim(0, 1.05)
    top.legend(fontsize=8)
    bottom.set_ylabel("forward passes per chunk")
    bottom.set_xticks(x, [t.removesuffix("-v3") for t in tasks], rotation=30, ha="right", fontsize=8)
    fig.suptitle(f"{records[0].get('env', '')} through lerobot-eval, batch {batch}: AR against Jacobi")
    fig.tight_layout()
    return atomic_save_figure(fig, path)


def write(args: argparse.Namespace, records: Sequence[dict[str, Any]]) -> None:
    report = {
        "benchmark": "pdvla bench suite (lerobot-eval)",
        "machine": machine_info(),
        "torch_threads_per_eval": args.threads,
        "jobs": args.jobs,
        "policy": display_path(args.policy),
        "env": args.env,
        "episodes_per_task": args.episodes,
        "seed": args.seed,
        "lerobot_args": list(args.lerobot_arg),
        "overall": overall(records),
        "records": list(records),
    }
    atomic_write_json(args.out, report)
    atomic_write_text(args.out.with_suffix(".md"), f"# {report['benchmark']}: {args.env}, {report['policy']}\n\n"
                      f"{args.episodes} episodes per task and setting, seeds from {args.seed}.\n\n{markdown(records)}")
    plot([{**r, "env": args.env} for r in records], args.out.with_suffix(".png"))


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="pdvla bench suite", description=__doc__.splitlines()[0])
    p.add_argument("--policy", type=Path, required=True, help="a LeRobot pdvla checkpoint folder")
    p.add_argument("--env", default="metaworld_pdvla", help="the --env.type of lerobot-eval")
    p.add_argument("--tasks", default="mt10", help="Meta-World tasks or groups, comma-separated, or a LIBERO suite "
                   "or SUITE/ID,ID (each task scored on its own)")  # fmt: skip
    p.add_argument("--settings", default="jacobi,jacobi_best", help=f"besides ar: any of {', '.join(SETTINGS)}")
    p.add_argument("--horizons", default="", help="also Jacobi (random init) at these horizons, comma-separated")
    p.add_argument("--episodes", type=int, default=10, help="per task and setting")
    p.add_argument("--batch-sizes", type=batch_sizes, default=[1], help="--eval.batch_size values, comma-separated")
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--threads", type=int, default=1, help="torch threads per lerobot-eval (OMP_NUM_THREADS)")
    p.add_argument("--jobs", type=int, default=1, help="tasks run side by side (one core each: at most the cores)")
    p.add_argument("--lerobot-arg", action="append", default=[], help="passed on to lerobot-eval (repeatable)")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/metaworld.json"))
    p.add_argument("--append", action="store_true", help="keep the other tasks already recorded in --out (the same "
                   "policy, env, episodes, seed and settings) and add this run's")  # fmt: skip
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if not (args.policy / "config.json").is_file():
        p.error(f"--policy {args.policy} holds no config.json: give a LeRobot pdvla checkpoint folder")
    if args.episodes < 1 or args.threads < 1 or args.jobs < 1:
        p.error("--episodes, --threads and --jobs must be positive")
    return args


def main(argv: Sequence[str] | None = None) -> list[dict[str, Any]]:
    args = parse_args(argv)
    try:
        horizons = [int(h) for h in args.horizons.split(",") if h.strip()]
        settings = settings_for([s for s in args.settings.split(",") if s.strip()], horizons)
        tasks = expand_tasks(args.env, args.tasks)
        earlier = previous_records(args, settings, tasks)
    except ValueError as err:
        raise SystemExit(f"pdvla bench suite: {err}") from err
    records = run(args, settings, tasks, earlier)
    print(markdown(records))
    return records
