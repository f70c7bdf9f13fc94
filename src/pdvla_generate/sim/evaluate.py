"""Closed-loop evaluation of a ``pdvla`` policy in MuJoCo: AR against Jacobi, per setting and seed.

Every setting runs the same seeds. Greedy Jacobi decoding must give the autoregressive actions, so
each Jacobi episode's action sequence is compared with the AR episode of the same seed and chunking
(``same_actions_as_ar``), not just its success. Execution frequency counts actions delivered per
second of policy compute (prefill, decoding and detokenising, as the paper's Hz), so the
simulator's own cost does not dilute the comparison. Results go to ``sim_eval.json`` (the record
keys are a contract other tools read), a Markdown table and two PNG plots, all written atomically.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from ..io import atomic_save_figure, atomic_write_json, atomic_write_text
from ..machine import machine_info

__all__ = [
    "EpisodeResult",
    "Setting",
    "chunk_compute_s",
    "default_settings",
    "evaluate",
    "markdown_table",
    "plot_results",
    "rollout",
    "summarize",
]

RECORD_KEYS = (
    "env", "decoding", "horizon", "init", "chunk_size", "episodes", "success_rate", "avg_episode_length", "hz",
    "tokens_per_s", "forward_passes_per_chunk", "fixed_tokens", "same_actions_as_ar",
)  # fmt: skip


@dataclass(frozen=True)
class Setting:
    """One evaluated configuration. ``chunk_size`` is the number of actions executed per model call."""

    decoding: str
    horizon: int | None = None
    init: str = "random"
    chunk_size: int | None = None
    refine: str = "none"
    temporal_ensemble: float | None = None  # ACT's coefficient; executes one ensembled action per call
    compiled: bool = False  # static cache + compiled forward (Jacobi's fixed-shape path; AR: transformers')
    bin_tolerance: int = 0  # approximate Jacobi: accept guessed action tokens within this many bins
    early_exit: int | None = None  # approximate Jacobi: end a block when a pass changes fewer tokens
    guess_head: str | None = None  # a folder with another guess head for init="head" (None: the policy's own)

    @property
    def approximate(self) -> bool:
        """Jacobi with a relaxed acceptance rule: its actions are not AR's by design."""
        return self.decoding == "jacobi" and (self.bin_tolerance > 0 or self.early_exit is not None)

    def __post_init__(self) -> None:
        from ..lerobot.configuration_pdvla import DECODINGS, INITS, REFINERS

        for name, value, allowed in (("decoding", self.decoding, DECODINGS), ("init", self.init, INITS),
                                     ("refine", self.refine, REFINERS)):  # fmt: skip
            if value not in allowed:
                raise ValueError(f"setting {name} must be one of {allowed}, got {value!r}")
        if self.guess_head is not None and not self.init.startswith("head"):
            raise ValueError(f"setting guess_head is read by init head or head_warm_start, not {self.init!r}")
        for name in ("horizon", "chunk_size"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
                raise ValueError(f"setting {name} must be a positive integer or null, got {value!r}")

    @property
    def label(self) -> str:
        chunk = f" c{self.chunk_size}" if self.chunk_size else ""
        chunk += "" if self.temporal_ensemble is None else f" te{self.temporal_ensemble:g}"
        chunk += " compiled" if self.compiled else ""
        if self.decoding == "autoregressive":
            return f"AR{chunk}"
        refine = "" if self.refine == "none" else f"+{self.refine}"
        rule = f" k{self.bin_tolerance}" if self.bin_tolerance else ""
        rule += "" if self.early_exit is None else f" exit<{self.early_exit}"
        head = "" if self.guess_head is None else f" [{Path(self.guess_head).name}]"
        return f"Jacobi h{self.horizon or 'l'} {self.init}{head}{refine}{rule}{chunk}"


def default_settings(action_dim: int, n_tokens: int, chunk_size: int) -> list[Setting]:
    """AR; Jacobi with horizons {D, 16, l} (the paper's {7, 16, 37}); warm start; chunk 1 against m."""
    horizons = sorted({action_dim, min(16, n_tokens), n_tokens})
    settings = [Setting("autoregressive", chunk_size=chunk_size)]
    settings += [Setting("jacobi", h, "random", chunk_size) for h in horizons]
    settings.append(Setting("jacobi", n_tokens, "warm_start", chunk_size))
    if chunk_size > 1:
        settings += [Setting("autoregressive", chunk_size=1), Setting("jacobi", n_tokens, "random", 1)]
    return settings


@dataclass
class EpisodeResult:
    seed: int
    success: bool
    length: int
    actions: np.ndarray
    chunks: list[dict[str, Any]]


def configure(policy: Any, setting: Setting) -> Setting:
    """Point a ``PDVLAPolicy`` at a setting (decoding knobs never change its weights); returns the
    setting with its defaults filled in (horizon: the whole chunk, chunk size: the model's)."""
    cfg = policy.config
    n_tokens = cfg.chunk_size * cfg.action_dim + 1
    jacobi = setting.decoding == "jacobi"
    cfg.decoding, cfg.horizon, cfg.init = setting.decoding, setting.horizon, setting.init
    cfg.n_action_steps = 1 if setting.temporal_ensemble is not None else setting.chunk_size or cfg.chunk_size
    cfg.refine = setting.refine
    cfg.temporal_ensemble_coeff = setting.temporal_ensemble
    cfg.compile = setting.compiled
    cfg.bin_tolerance, cfg.early_exit = setting.bin_tolerance, setting.early_exit
    use_head(policy, setting.guess_head)
    policy.reset()
    policy.forget()
    horizon = (setting.horizon or n_tokens) if jacobi else None
    init = setting.init if jacobi else "random"
    refine = setting.refine if jacobi else "none"
    return Setting(
        setting.decoding, horizon, init, cfg.n_action_steps, refine, setting.temporal_ensemble, setting.compiled,
        setting.bin_tolerance, setting.early_exit, setting.guess_head,
    )  # fmt: skip


def use_head(policy: Any, folder: str | None) -> None:
    """Attach the guess head saved in ``folder``, or give the policy back the head it was loaded with."""
    from ..guess_head import GuessHead

    vla = policy.vla
    if not hasattr(vla, "own_guess_head"):
        vla.own_guess_head = vla.guess_head
    vla.attach_guess_head(vla.own_guess_head if folder is None else GuessHead.load(folder))


def policy_batch(obs: dict[str, Any], task: str) -> dict[str, Any]:
    from lerobot.envs.utils import preprocess_observation

    batch = preprocess_observation(obs)
    batch["task"] = [task]
    return batch


def rollout(
    policy: Any, env: Any, seed: int, on_query: Callable[[dict[str, Any]], None] | None = None
) -> EpisodeResult:
    """One episode. The camera is rendered only for the observations the policy will read.

    ``on_query(batch)`` runs after each step at which the policy decoded a chunk, with the batch it read
    (e.g. to decode the same observation with another decoder)."""
    policy.reset()
    obs, _ = env.reset(seed=seed)
    actions, success, done = [], False, False
    while not done:
        batch, query = policy_batch(obs, env.task_description), policy.queue_empty
        with torch.no_grad():
            action = policy.select_action(batch)[0].cpu().numpy()
        if on_query is not None and query:
            on_query(batch)
        actions.append(action)
        obs, _, terminated, truncated, info = env.step(action, render=policy.queue_empty)
        success = success or bool(info["is_success"])
        done = terminated or truncated
    return EpisodeResult(seed, success, len(actions), np.stack(actions), list(policy.decode_log))


def chunk_compute_s(chunk: dict[str, Any]) -> float:
    """Policy compute of one decoded chunk (prefill, decoding, detokenising): the time Hz is counted over."""
    return chunk["prefill_time_s"] + chunk["decode_time_s"] + chunk["detokenize_time_s"]


def summarize(
    env_name: str, setting: Setting, results: Sequence[EpisodeResult], reference: Sequence[EpisodeResult] | None
) -> dict[str, Any]:
    """One ``sim_eval.json`` record from the episodes of a setting (``reference``: AR, same seeds)."""
    chunks = [c for r in results for c in r.chunks]
    compute = sum(chunk_compute_s(c) for c in chunks)
    tokens = sum(c["new_tokens"] * c["batch_size"] for c in chunks)
    delivered = sum(r.length for r in results)
    per_chunk = [c["new_tokens"] / chunk_compute_s(c) for c in chunks]
    same = None
    if (setting.decoding == "jacobi" or setting.compiled) and reference is not None:
        same = all(
            a.actions.shape == b.actions.shape and np.array_equal(a.actions, b.actions)
            for a, b in zip(results, reference, strict=True)
        )
    return {
        "env": env_name,
        "setting": setting.label,
        "decoding": setting.decoding,
        "horizon": setting.horizon if setting.decoding == "jacobi" else None,
        "init": setting.init if setting.decoding == "jacobi" else None,
        "refine": setting.refine,
        "temporal_ensemble": setting.temporal_ensemble,
        "compiled": setting.compiled,
        "bin_tolerance": setting.bin_tolerance,
        "early_exit": setting.early_exit,
        "guess_head": setting.guess_head,
        "approximate": setting.approximate,
        "chunk_size": setting.chunk_size,
        "episodes": len(results),
        "seeds": [r.seed for r in results],
        "success_rate": float(np.mean([r.success for r in results])),
        "successes": [bool(r.success) for r in results],
        "avg_episode_length": float(np.mean([r.length for r in results])),
        "hz": delivered / compute if compute else None,
        "tokens_per_s": tokens / compute if compute else None,
        "tokens_per_s_min": float(np.min(per_chunk)),
        "tokens_per_s_max": float(np.max(per_chunk)),
        "forward_passes_per_chunk": float(np.mean([c["forward_passes"] for c in chunks])),
        "fixed_tokens": float(np.mean([c["fixed_tokens"] for c in chunks])),
        "chunks": len(chunks),
        "fallback_chunks": sum(1 for c in chunks if c.get("fallback_rows")),
        "compute_time_s": compute,
        "episode_hz": [r.length / sum(chunk_compute_s(c) for c in r.chunks) for r in results],
        "same_actions_as_ar": same,
    }


def evaluate(
    policy: Any,
    make_env: Callable[[], Any],
    env_name: str,
    settings: Sequence[Setting],
    seeds: Sequence[int],
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Run every setting on every seed, interleaved (each seed under every setting in turn), so that a
    change in the machine's load hits AR and Jacobi alike; Jacobi is checked against AR with the same
    chunking. Each setting keeps its own n-gram pool across its episodes, as a deployed policy would."""
    env = make_env()
    filled = [configure(policy, s) for s in settings]
    results: list[list[EpisodeResult]] = [[] for _ in settings]
    pools: dict[int, Any] = {}
    bar = tqdm(total=len(seeds) * len(settings), desc=env_name, disable=not progress)
    try:
        warmup = {i: warm_up(policy, env, s, int(seeds[0])) for i, s in enumerate(settings) if s.compiled}
        for seed in seeds:
            for i, requested in enumerate(settings):
                bar.set_postfix(seed=seed, setting=filled[i].label)
                configure(policy, requested)
                policy.ngram_pool = pools.get(i)
                results[i].append(rollout(policy, env, int(seed)))
                pools[i] = policy.ngram_pool
                bar.update()
    finally:
        bar.close()
        env.close()
    ar = sorted((s.compiled, i) for i, s in enumerate(filled) if s.decoding == "autoregressive")  # eager AR first
    references: dict[int | None, list[EpisodeResult]] = {}
    for _, i in ar:
        references.setdefault(filled[i].chunk_size, results[i])
    records = [summarize(env_name, s, r, references.get(s.chunk_size)) for s, r in zip(filled, results)]
    for i, record in enumerate(records):
        record["warmup_s"] = warmup.get(i)
    return records


def warm_up(policy: Any, env: Any, setting: Setting, seed: int) -> float:
    """Seconds of one chunk decoded and thrown away: a compiled setting compiles here, outside the timed episodes."""
    configure(policy, setting)
    obs, _ = env.reset(seed=seed)
    start = time.perf_counter()
    with torch.no_grad():
        policy.select_action(policy_batch(obs, env.task_description))
    return time.perf_counter() - start


def policy_name(record: dict[str, Any]) -> str:
    """A short name for the evaluated checkpoint: its folder (or the run folder of ``<run>/lerobot``)."""
    path = Path(str(record.get("policy") or "policy"))
    return path.parent.name if path.name == "lerobot" else path.name


def markdown_table(records: Sequence[dict[str, Any]]) -> str:
    columns = ("env", "policy", "setting", "episodes", "success", "avg length", "Hz", "tokens/s", "passes/chunk",
               "fixed", "same as AR")  # fmt: skip
    head = "| " + " | ".join(columns) + " |"
    rows = [head, "|" + "---|" * len(columns)]
    for r in records:
        same = "" if r["same_actions_as_ar"] is None else ("yes" if r["same_actions_as_ar"] else "**no**")
        same = "no (approximate)" if r.get("approximate") and same == "**no**" else same
        rows.append(
            f"| {r['env']} | {policy_name(r)} | {r['setting']} | {r['episodes']} | {r['success_rate']:.2f} | "
            f"{r['avg_episode_length']:.1f} | {r['hz']:.1f} | {r['tokens_per_s']:.0f} | "
            f"{r['forward_passes_per_chunk']:.2f} | {r['fixed_tokens']:.2f} | {same} |"
        )
    return "\n".join(rows) + "\n"


def run_groups(records: Sequence[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """Records grouped by env, policy and run, in first-seen order: Hz is comparable only within a run
    (the machine's load changes between runs), so each group gets its own panel."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for r in records:
        key = f"{r['env']} · {policy_name(r)}" + (f" · run {r['run_id']}" if r.get("run_id") else "")
        groups.setdefault(key, []).append(r)
    return groups


def _run_panels(plt: Any, groups: dict[str, list[dict[str, Any]]], panel_height: float) -> tuple[Any, list]:
    """A figure with one titled subfigure per run group (three across), paired with its records."""
    cols = min(3, len(groups))
    rows = -(-len(groups) // cols)
    width = max(5.0, 0.75 * max(len(g) for g in groups.values()))
    fig = plt.figure(figsize=(cols * width, rows * panel_height), layout="constrained")
    panels = []
    for sub, (title, group) in zip(np.ravel(fig.subfigures(rows, cols, squeeze=False)), groups.items()):
        sub.suptitle(title, fontsize=9)
        panels.append((sub, group))
    return fig, panels


def plot_results(records: Sequence[dict[str, Any]], out_dir: Path) -> list[Path]:
    """``sim_eval_success_hz.png`` (success and Hz per setting) and ``sim_eval_speed.png`` (tokens/s
    min/avg/max per setting, the paper's Fig. 4), one panel per run (``run_groups``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = run_groups(records)
    paths = [out_dir / "sim_eval_success_hz.png", out_dir / "sim_eval_speed.png"]

    fig, panels = _run_panels(plt, groups, 5.2)
    for sub, group in panels:
        top, bottom = sub.subplots(2, 1, sharex=True)
        x = np.arange(len(group))
        top.bar_label(top.bar(x, [r["success_rate"] for r in group], color="tab:green"), fmt="%.2f", fontsize=7)
        top.set(ylabel="success rate", ylim=(0, 1.15))
        bottom.bar_label(bottom.bar(x, [r["hz"] for r in group], color="tab:blue"), fmt="%.1f", fontsize=7)
        bottom.margins(y=0.12)
        bottom.set_ylabel("execution frequency (Hz)")
        bottom.set_xticks(x, [r["setting"] for r in group], rotation=35, ha="right", fontsize=8)
    atomic_save_figure(fig, paths[0])

    fig, panels = _run_panels(plt, groups, 3.8)
    for sub, group in panels:
        ax = sub.subplots()
        x = np.arange(len(group))
        avg = np.array([r["tokens_per_s"] for r in group])
        low = avg - np.array([r["tokens_per_s_min"] for r in group])
        high = np.array([r["tokens_per_s_max"] for r in group]) - avg
        ax.errorbar(x, avg, yerr=np.stack([low, high]), fmt="o", capsize=6)
        ax.set_xticks(x, [r["setting"] for r in group], rotation=35, ha="right", fontsize=8)
        ax.set_ylabel("tokens/s: min / avg / max")
    atomic_save_figure(fig, paths[1])
    return paths


def write_results(records: Sequence[dict[str, Any]], out_dir: str | Path, extra: dict[str, Any] | None = None) -> Path:
    """``sim_eval.json`` (``{"machine", "runs"}``), ``sim_eval.md`` and the plots, each written atomically."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    payload = {"machine": machine_info(), "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), **(extra or {})}
    payload["runs"] = list(records)
    path = atomic_write_json(out_dir / "sim_eval.json", payload)
    atomic_write_text(out_dir / "sim_eval.md", markdown_table(records))
    plot_results(records, out_dir)
    return path


def settings_from_dicts(items: Sequence[dict[str, Any]]) -> list[Setting]:
    return [Setting(**item) for item in items]


def settings_to_dicts(settings: Sequence[Setting]) -> list[dict[str, Any]]:
    return [asdict(s) for s in settings]
