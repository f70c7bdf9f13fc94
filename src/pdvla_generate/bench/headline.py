"""The README's headline figure: AR against Jacobi in closed loop, Hz and passes per chunk, per env.

Hz depends on the machine's load, so each env's bars come from one run (one ``run_id``): the AR
reference, the paper's setting (random initial guess, the whole chunk in one block) and the fastest
training-free Jacobi setting of that run. Records without a ``run_id`` are skipped, because nothing
says they were timed side by side.

    python -m pdvla_generate.bench.headline [benchmarks/results]
"""

from __future__ import annotations

import json
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..io import atomic_save_figure
from .plots import _pyplot

__all__ = ["ENV_TITLES", "HeadlineRun", "plot_headline", "select_headline_runs", "write_headline"]

ENV_TITLES = {"so101": "SO-101 pick-and-place", "aloha": "ALOHA transfer-cube"}


@dataclass(frozen=True)
class HeadlineRun:
    """The three records one env's bars show, all from one run."""

    env: str
    run_id: str
    ar: dict[str, Any]
    paper: dict[str, Any]
    best: dict[str, Any]


def _group_key(record: Mapping[str, Any]) -> tuple[Any, ...]:
    # One run may hold several chunkings or policies; only records that match on all of these compare.
    keys = ("env", "run_id", "policy", "chunk_size", "temporal_ensemble")
    return tuple(record.get(k) for k in keys)


def _plain(record: Mapping[str, Any]) -> bool:
    return record.get("refine") in (None, "none")


def _paper_setting(group: Sequence[Mapping[str, Any]]) -> dict[str, Any] | None:
    """Random initial guess, no refiner, the largest horizon (the whole chunk) of the group."""
    random = [r for r in group if r["decoding"] == "jacobi" and r.get("init") == "random" and _plain(r)]
    return dict(max(random, key=lambda r: r["horizon"] or 0)) if random else None


def select_headline_runs(
    records: Sequence[Mapping[str, Any]], run_ids: Mapping[str, str] | None = None
) -> list[HeadlineRun]:
    """Per env, the run to show: the given ``run_ids[env]``, else the run with the most settings.

    A run qualifies when it holds an AR record and the paper's setting for the same policy and chunking.
    Compiled settings are left out: the figure compares decoders on the same eager forward.
    """
    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for record in records:
        if record.get("run_id") and not record.get("compiled"):
            groups.setdefault(_group_key(record), []).append(dict(record))
    chosen: dict[str, HeadlineRun] = {}
    ranked = sorted(groups.items(), key=lambda kv: (len(kv[1]), kv[0][1]), reverse=True)
    for (env, run_id, *_), group in ranked:
        if env in chosen or (run_ids and env in run_ids and run_ids[env] != run_id):
            continue
        ar = next((r for r in group if r["decoding"] == "autoregressive"), None)
        paper = _paper_setting(group)
        if ar is None or paper is None:
            continue
        best = max((r for r in group if r["decoding"] == "jacobi"), key=lambda r: r["hz"])
        chosen[env] = HeadlineRun(env, run_id, ar, paper, best)
    missing = sorted(set(run_ids or {}) - set(chosen))
    if missing:
        raise ValueError(f"no run with AR and the paper's Jacobi setting for {missing} (run_ids={dict(run_ids or {})})")
    order = {env: i for i, env in enumerate(ENV_TITLES)}
    return sorted(chosen.values(), key=lambda run: (order.get(run.env, len(order)), run.env))


def setting_label(record: Mapping[str, Any]) -> str:
    """A short bar label: ``AR`` or ``Jacobi h21`` plus its initial guess and refiner."""
    if record["decoding"] == "autoregressive":
        return "AR"
    parts = [f"Jacobi h{record['horizon']}", str(record.get("init") or "random").replace("_", " ")]
    if not _plain(record):
        parts.append(f"+ {record['refine'].replace('ngram', 'n-gram')}")
    return "\n".join([parts[0], " ".join(parts[1:])])


def _bars(run: HeadlineRun) -> list[dict[str, Any]]:
    return [run.ar, run.paper] if run.best == run.paper else [run.ar, run.paper, run.best]


def _policy_name(record: Mapping[str, Any]) -> str:
    path = Path(str(record.get("policy")))
    return path.parent.name if path.name == "lerobot" else path.name  # `pdvla sim train` exports to <run>/lerobot


def _title(run: HeadlineRun) -> str:
    bars = _bars(run)
    success = " / ".join(f"{s:.2f}" for s in sorted({r["success_rate"] for r in bars}))
    same = all(r.get("same_actions_as_ar") for r in bars[1:])
    return (
        f"{ENV_TITLES.get(run.env, run.env)}: {run.paper['horizon']} tokens per chunk, "
        f"{run.ar['chunk_size']} actions executed per chunk\n"
        f"policy {_policy_name(run.ar)}, {run.ar['episodes']} seeds, run {run.run_id}, success {success}; "
        + ("the same actions as AR on every seed" if same else "ACTIONS DIFFER FROM AR")
    )


def plot_headline(runs: Sequence[HeadlineRun], path: str | Path) -> Path:
    """One row per env: Hz and passes per chunk of AR, the paper's setting and the best setting."""
    if not runs:
        raise ValueError("no runs to plot")
    plt = _pyplot()
    fig, axes = plt.subplots(len(runs), 2, figsize=(11, 3.9 * len(runs)), squeeze=False)
    colors = ("tab:gray", "tab:blue", "tab:green")
    for row, run in zip(axes, runs):
        bars = _bars(run)
        labels = [setting_label(r) for r in bars]
        labels[1] += " (the paper)"
        for ax, key in zip(row, ("hz", "forward_passes_per_chunk")):
            values = [float(r[key]) for r in bars]
            drawn = ax.bar(range(len(bars)), values, color=colors[: len(bars)])
            base = values[0]
            for i, (rect, value) in enumerate(zip(drawn, values)):
                ratio = f" ({value / base:.2f}x)" if key == "hz" else f" ({base / value:.1f}x fewer)"
                ratio = "" if i == 0 else ratio
                ax.text(rect.get_x() + rect.get_width() / 2, value, f"{value:.1f}{ratio}", ha="center", va="bottom")
            ax.set_xticks(range(len(bars)), labels, fontsize=9)
            ax.set_ylim(0, max(values) * 1.18)
            ax.set_ylabel("actions per second (Hz)" if key == "hz" else "forward passes per chunk")
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.5 / fig.get_figheight()), h_pad=5.0)
    # tight_layout ignores figure texts, so the env titles are placed over each row after it.
    for row, run in zip(axes, runs):
        fig.text(0.5, row[0].get_position().y1 + 0.01, _title(run), ha="center", va="bottom", fontsize=10)
    return atomic_save_figure(fig, path)


def write_headline(
    results_dir: str | Path = Path("benchmarks/results"), run_ids: Mapping[str, str] | None = None
) -> Path:
    """Read ``sim_eval.json`` in ``results_dir`` and write ``headline.png`` beside it."""
    results_dir = Path(results_dir)
    records = json.loads((results_dir / "sim_eval.json").read_text())["runs"]
    return plot_headline(select_headline_runs(records, run_ids), results_dir / "headline.png")


if __name__ == "__main__":
    print(write_headline(*sys.argv[1:2]))
