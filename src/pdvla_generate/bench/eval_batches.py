"""``pdvla bench eval``: the closed loop at ``lerobot-eval --eval.batch_size=N``, AR against Jacobi.

Each batch size gets a vector of N MuJoCo envs built by LeRobot's ``make_env`` and is scored by
``lerobot.scripts.lerobot_eval.eval_policy``, the loop ``lerobot-eval`` runs, with the processors
``lerobot-eval`` builds. Every setting (AR, Jacobi committing jointly, Jacobi row by row, Jacobi
``horizon="auto"``) runs the same seeds, in rotated order, ``--repeats`` times; "auto" first runs
one untimed evaluation on other seeds per batch size, where it measures its pass cost and tries
each width. A setting's actions are the AR actions when every chunk's tokens, call by call and env
by env, equal AR's (same seeds and the same actions give the same episodes). The time per setting
is the policy's own compute (``predict_action_chunks``: prefill + decoding + detokenising, summed
over the calls) and the wall time of the whole evaluation (envs and rendering included).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from ..io import atomic_write_json, atomic_write_text
from ..machine import machine_info
from ..policies import checkpoint_path, display_path
from .batches import batch_sizes
from .tables import markdown_rows, ratio, yes_no

__all__ = ["SETTINGS", "main", "markdown_table", "run"]

SETTINGS: dict[str, dict[str, Any]] = {
    "ar": {"decoding": "autoregressive"},
    "jacobi_joint": {"decoding": "jacobi", "per_row": False},
    "jacobi_rows": {"decoding": "jacobi"},
    "jacobi_auto": {"decoding": "jacobi", "horizon_auto": True},
}
COMPILED: dict[str, dict[str, Any]] = {  # --compiled: the same on static caches with compiled forwards
    "ar_compiled": {"decoding": "autoregressive", "compile": True},
    "jacobi_rows_compiled": {"decoding": "jacobi", "compile": True},
    "jacobi_auto_compiled": {"decoding": "jacobi", "horizon_auto": True, "compile": True},
}


def _configure(policy: Any, options: dict[str, Any]) -> None:
    cfg = policy.config
    cfg.decoding = options["decoding"]
    cfg.per_row = options.get("per_row", True)
    cfg.horizon_auto = options.get("horizon_auto", False)
    cfg.compile = options.get("compile", False)
    cfg.horizon, cfg.init, cfg.refine = None, "random", "none"
    policy.reset()
    policy.forget()
    policy.call_log = []


def _evaluate(policy: Any, env_cfg: Any, batch: int, episodes: int, seed: int) -> tuple[dict, float]:
    from lerobot.envs.factory import make_env, make_env_pre_post_processors
    from lerobot.scripts.lerobot_eval import eval_policy

    from ..lerobot.processor_pdvla import make_pdvla_pre_post_processors

    envs = make_env(env_cfg, n_envs=batch)
    vec = next(iter(next(iter(envs.values())).values()))
    pipelines = (*make_env_pre_post_processors(env_cfg, policy.config), *make_pdvla_pre_post_processors(policy.config))
    start = time.perf_counter()
    try:
        info = eval_policy(vec, policy, *pipelines, n_episodes=episodes, start_seed=seed)
    finally:
        vec.close()
    return info, time.perf_counter() - start


def run(
    policy: Any,
    env_cfg: Any,
    batches: Sequence[int],
    episodes_per_env: int,
    repeats: int,
    seed: int,
    progress: bool,
    settings: dict[str, dict[str, Any]] = SETTINGS,
) -> list[dict[str, Any]]:
    """One record per (batch size, setting)."""
    records = []
    bar = tqdm(total=len(batches) * len(settings) * repeats, desc="lerobot-eval batches", disable=not progress)
    for batch in batches:
        episodes = batch * episodes_per_env
        compute: dict[str, list[float]] = {name: [] for name in settings}
        wall: dict[str, list[float]] = {name: [] for name in settings}
        passes: dict[str, list[float]] = {name: [] for name in settings}
        tokens: dict[str, list[np.ndarray]] = {}
        success: dict[str, float] = {}
        same = {name: True for name in settings}
        for options in settings.values():  # untimed: compiles; "auto" measures its pass cost, tries each width
            if options.get("horizon_auto") or options.get("compile"):
                _configure(policy, options)
                _evaluate(policy, env_cfg, batch, episodes, seed + 10_000)
        for repeat in range(repeats):
            names = list(settings)
            names = names[repeat % len(names) :] + names[: repeat % len(names)]
            for name in names:
                _configure(policy, settings[name])
                info, seconds = _evaluate(policy, env_cfg, batch, episodes, seed)
                log = policy.call_log
                compute[name].append(sum(entry["total_time_s"] for entry in log))
                wall[name].append(seconds)
                passes[name].append(statistics.mean(entry["forward_passes"] for entry in log))
                calls = [np.asarray(entry["token_ids"]) for entry in log]
                success[name] = info["aggregated"]["pc_success"]
                if name in tokens:
                    same[name] &= _same(tokens[name], calls)
                tokens[name] = calls
                bar.update()
        for name in settings:
            same[name] &= _same(tokens["ar"], tokens[name])
            records.append(
                {
                    "batch_size": batch,
                    "setting": name,
                    **settings[name],
                    "episodes": episodes,
                    "repeats": repeats,
                    "calls_per_eval": len(tokens[name]),
                    "policy_s": statistics.median(compute[name]),
                    "eval_wall_s": statistics.median(wall[name]),
                    "policy_speedup_vs_ar": statistics.median(compute["ar"]) / statistics.median(compute[name]),
                    "eval_speedup_vs_ar": statistics.median(wall["ar"]) / statistics.median(wall[name]),
                    "passes_per_call": statistics.mean(passes[name]),
                    "pc_success": success[name],
                    "same_actions_as_ar": same[name],
                }
            )
    bar.close()
    return records


def _same(a: list[np.ndarray], b: list[np.ndarray]) -> bool:
    return len(a) == len(b) and all(x.shape == y.shape and bool((x == y).all()) for x, y in zip(a, b))


HEADER = ("batch (envs)", "setting", "policy s", "policy vs AR", "eval wall s", "eval vs AR", "passes/call")
HEADER += ("success %", "same actions as AR")


def markdown_table(records: Sequence[dict[str, Any]]) -> str:
    return markdown_rows(
        HEADER,
        (
            [str(r["batch_size"]), r["setting"], f"{r['policy_s']:.2f}", ratio(r["policy_speedup_vs_ar"])]
            + [f"{r['eval_wall_s']:.2f}", ratio(r["eval_speedup_vs_ar"]), f"{r['passes_per_call']:.1f}"]
            + [f"{r['pc_success']:.0f}", yes_no(r["same_actions_as_ar"])]
            for r in records
        ),
    )


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="pdvla bench eval", description=__doc__.splitlines()[0])
    p.add_argument("--env", choices=("so101", "aloha"), default="so101")
    p.add_argument("--policy", type=Path, default=None, help="LeRobot pdvla checkpoint (default: the shipped one)")
    p.add_argument("--batches", type=batch_sizes, default="1,4,16", help="--eval.batch_size values, comma-separated")
    p.add_argument("--episodes-per-env", type=int, default=1)
    p.add_argument("--episode-length", type=int, default=None, help="steps per episode (default: the env's)")
    p.add_argument("--image-size", type=int, default=None, help="SO-101 camera size (default: the env's)")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--compiled", action="store_true", help="also AR and Jacobi on static caches, compiled")
    p.add_argument("--out", type=Path, default=None, help="default: benchmarks/results/eval_batches_<env>.json")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.repeats < 1 or args.episodes_per_env < 1:
        p.error("--repeats and --episodes-per-env must be positive")
    args.policy = args.policy or checkpoint_path(f"{args.env}_pdvla")
    args.out = args.out or Path(f"benchmarks/results/eval_batches_{args.env}.json")
    return args


def main(argv: Sequence[str] | None = None) -> list[dict[str, Any]]:
    args = parse_args(argv)
    try:
        from ..lerobot import AlohaPDVLAEnv, SO101PDVLAEnv
        from ..lerobot.modeling_pdvla import PDVLAPolicy
    except ImportError as err:
        raise SystemExit(f"pdvla bench eval needs lerobot and mujoco ({err}); use .venv-sim/bin/pdvla") from err
    env_cfg = SO101PDVLAEnv() if args.env == "so101" else AlohaPDVLAEnv()
    if args.episode_length is not None:
        env_cfg = dataclasses.replace(env_cfg, episode_length=args.episode_length)
    if args.image_size is not None and args.env == "so101":
        env_cfg = dataclasses.replace(env_cfg, image_size=args.image_size)
    policy = PDVLAPolicy.from_pretrained(str(args.policy))
    settings = {**SETTINGS, **(COMPILED if args.compiled else {})}
    progress = not args.no_progress
    records = run(policy, env_cfg, args.batches, args.episodes_per_env, args.repeats, args.seed, progress, settings)
    report = {
        "benchmark": "pdvla bench eval (lerobot-eval's eval_policy)",
        "machine": machine_info(),
        "policy": display_path(args.policy),
        "env": f"{args.env}_pdvla",
        "episode_length": env_cfg.episode_length,
        "records": records,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out, report)
    table = markdown_table(records)
    atomic_write_text(args.out.with_suffix(".md"), f"# {report['benchmark']}: {report['env']}\n\n{table}")
    print(table)
    return records
