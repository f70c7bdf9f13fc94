"""``pdvla bench approximate``: what the opt-in approximate rules trade, against exact AR on the same seeds.

Relaxed acceptance (``bin_tolerance=k``) and early exit (``early_exit=c``) save passes by committing tokens
that greedy decoding would not, so their episodes leave AR's actions and their success may move. This
report reads closed-loop runs (``pdvla sim eval`` records, every setting on the same seeds, interleaved)
and puts each setting beside exact AR: success with its 95% Wilson interval, the paired difference to AR
on the same seeds with a bootstrap interval, whether the success stays inside AR's interval, passes per
chunk, Hz and the ratio to AR's Hz within the run. ``approximate.{json,md,png}``; the plot is success
against passes per chunk, one panel per env, AR's interval shaded.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..io import atomic_save_figure, atomic_write_json, atomic_write_text
from ..machine import machine_info
from .plots import _pyplot
from .tables import markdown_rows, wilson_interval

__all__ = ["main", "paired_difference", "trade_rows"]


def paired_difference(
    ours: Sequence[bool], reference: Sequence[bool], resamples: int = 4000, seed: int = 0
) -> tuple[float, float, float]:
    """Success rate difference ``ours - reference`` over the same seeds, and its 95% percentile-bootstrap
    interval (seeds resampled in pairs, so what both settings share does not widen it)."""
    a, b = np.asarray(ours, dtype=float), np.asarray(reference, dtype=float)
    if a.shape != b.shape or not len(a):
        raise ValueError(f"paired outcomes need the same non-empty seeds, got {len(a)} and {len(b)}")
    diff = a - b
    draws = np.random.default_rng(seed).integers(0, len(diff), size=(resamples, len(diff)))
    means = diff[draws].mean(axis=1)
    low, high = np.percentile(means, [2.5, 97.5])
    return float(diff.mean()), float(low), float(high)


def trade_rows(records: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per setting of one env's run, each against that run's eager AR with the same chunking."""
    rows = []
    for record in records:
        ar = next(
            (r for r in records if r["decoding"] == "autoregressive" and not r["compiled"]
             and r["chunk_size"] == record["chunk_size"] and r["seeds"] == record["seeds"]),
            None,
        )  # fmt: skip
        if ar is None:
            raise SystemExit(f"{record['env']} {record['setting']}: no AR run on the same seeds to compare with")
        n, wins = len(record["successes"]), sum(record["successes"])
        low, high = wilson_interval(wins, n)
        ar_low, ar_high = wilson_interval(sum(ar["successes"]), len(ar["successes"]))
        diff, diff_low, diff_high = paired_difference(record["successes"], ar["successes"])
        rule = "exact" if not record.get("approximate") else (
            f"bin_tolerance={record['bin_tolerance']}" if record.get("bin_tolerance") else
            f"early_exit={record['early_exit']}"
        )  # fmt: skip
        rows.append(
            {
                "env": record["env"], "setting": record["setting"], "decoding": record["decoding"], "rule": rule,
                "approximate": bool(record.get("approximate")), "episodes": n, "success_rate": wins / n,
                "success_ci95": [low, high], "ar_success_rate": ar["success_rate"], "ar_ci95": [ar_low, ar_high],
                "difference_vs_ar": diff, "difference_ci95": [diff_low, diff_high],
                "inside_ar_ci95": ar_low <= wins / n <= ar_high,
                "passes_per_chunk": record["forward_passes_per_chunk"], "hz": record["hz"],
                "hz_vs_ar": record["hz"] / ar["hz"] if record["hz"] and ar["hz"] else None,
                "same_actions_as_ar": record["same_actions_as_ar"], "policy": record.get("policy"),
                "seeds": [min(record["seeds"]), max(record["seeds"])],
            }
        )  # fmt: skip
    return rows


def best_inside(rows: Sequence[dict[str, Any]]) -> dict[str, Any] | None:
    """The approximate setting with the fewest passes whose success stays inside AR's 95% interval."""
    inside = [r for r in rows if r["approximate"] and r["inside_ar_ci95"]]
    return min(inside, key=lambda r: r["passes_per_chunk"]) if inside else None


def markdown(rows: Sequence[dict[str, Any]]) -> str:
    header = ["env", "setting", "rule", "success [95% CI]", "vs AR, same seeds [95% CI]", "inside AR's CI",
              "passes/chunk", "Hz", "vs AR Hz", "AR's actions"]  # fmt: skip
    cells = []
    for r in rows:
        same = "-" if r["same_actions_as_ar"] is None else ("yes" if r["same_actions_as_ar"] else "no")
        cells.append([
            r["env"], r["setting"], r["rule"],
            f"{r['success_rate']:.2f} [{r['success_ci95'][0]:.2f}, {r['success_ci95'][1]:.2f}]",
            f"{r['difference_vs_ar']:+.2f} [{r['difference_ci95'][0]:+.2f}, {r['difference_ci95'][1]:+.2f}]",
            "yes" if r["inside_ar_ci95"] else "NO", f"{r['passes_per_chunk']:.2f}",
            f"{r['hz']:.1f}" if r["hz"] else "-", f"{r['hz_vs_ar']:.2f}x" if r["hz_vs_ar"] else "-", same,
        ])  # fmt: skip
    text = markdown_rows(header, cells)
    for env in dict.fromkeys(r["env"] for r in rows):
        best = best_inside([r for r in rows if r["env"] == env])
        text += f"\n{env}: fewest passes inside AR's 95% interval: " + (
            f"{best['setting']} ({best['passes_per_chunk']:.2f} passes/chunk, success {best['success_rate']:.2f})"
            if best else "none of the approximate settings"
        )  # fmt: skip
    return text + "\n"


def x_all(rows: Sequence[dict[str, Any]]) -> list[float]:
    return [r["passes_per_chunk"] for r in rows]


def plot(rows: Sequence[dict[str, Any]], path: Path) -> Path:
    """Success against passes per chunk, one panel per env; error bars are 95% Wilson intervals."""
    plt = _pyplot()
    envs = list(dict.fromkeys(r["env"] for r in rows))
    fig, axes = plt.subplots(1, len(envs), figsize=(6 * len(envs), 4.2), squeeze=False)
    for ax, env in zip(axes[0], envs):
        mine = [r for r in rows if r["env"] == env]
        ar = next(r for r in mine if r["decoding"] == "autoregressive")
        ax.axhspan(*ar["ar_ci95"], color="0.85", label="exact AR's 95% interval")
        for kind, marker, colour, name in (("exact", "s", "k", "exact (AR, Jacobi)"),
                                           ("bin_tolerance", "o", "tab:blue", "relaxed acceptance, k bins"),
                                           ("early_exit", "^", "tab:red", "early exit, < c changes")):  # fmt: skip
            group = [r for r in mine if r["rule"].startswith(kind)]
            if not group:
                continue
            x = [r["passes_per_chunk"] for r in group]
            y = [r["success_rate"] for r in group]
            err = np.array([[r["success_rate"] - r["success_ci95"][0], r["success_ci95"][1] - r["success_rate"]]
                            for r in group]).T  # fmt: skip
            ax.errorbar(x, y, yerr=err, fmt=marker, color=colour, capsize=3, label=name)
            for r in group:
                label = {"bin_tolerance": "k=", "early_exit": "c="}.get(kind, "") + r["rule"].split("=")[-1]
                if kind == "exact":
                    label = "AR" if r["decoding"] == "autoregressive" else "Jacobi"
                ax.annotate(label, (r["passes_per_chunk"], r["success_rate"]), textcoords="offset points",
                            xytext=(4, 4), fontsize=8)  # fmt: skip
        ax.set_xscale("log")
        ticks = [t for t in (1, 2, 3, 5, 10, 20, 50, 100) if min(x_all(mine)) / 1.5 <= t <= max(x_all(mine)) * 1.5]
        ax.set_xticks(ticks, [str(t) for t in ticks])
        ax.minorticks_off()
        ax.set_xlabel("forward passes per chunk (log)")
        ax.set_ylabel("closed-loop success")
        ax.set_title(f"{env}: {ar['episodes']} seeds, same seeds for every setting")
        ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    return atomic_save_figure(fig, path)


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="pdvla bench approximate", description=__doc__)
    p.add_argument("runs", nargs="+", type=Path, help="sim_eval.json files (pdvla sim eval), one or more envs")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/approximate.json"))
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> list[dict[str, Any]]:
    args = parse_args(argv)
    rows: list[dict[str, Any]] = []
    sources = []
    for path in args.runs:
        if not path.exists():
            raise SystemExit(f"{path} does not exist: run pdvla sim eval with --out {path.parent} first")
        report = json.loads(path.read_text(encoding="utf-8"))
        rows += trade_rows(report["runs"])
        sources.append({"file": path.name, "folder": path.parent.name, "machine": report.get("machine")})
    best = {env: best_inside([r for r in rows if r["env"] == env]) for env in dict.fromkeys(r["env"] for r in rows)}
    out = {"machine": machine_info(), "sources": sources, "rows": rows,
           "fewest_passes_inside_ar_ci95": {env: b and b["setting"] for env, b in best.items()}}  # fmt: skip
    atomic_write_json(args.out, out)
    text = markdown(rows)
    atomic_write_text(args.out.with_suffix(".md"), text)
    plot(rows, args.out.with_suffix(".png"))
    print(text)
    return rows
