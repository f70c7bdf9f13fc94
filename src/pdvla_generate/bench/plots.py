"""PNGs of the benchmark results: the paper's decoding-horizon table, its Fig. 4, and the pass-cost curves."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..io import atomic_save_figure

__all__ = ["plot_decoding_speed", "plot_pass_cost"]


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_decoding_speed(records: Sequence[dict[str, Any]], out_dir: Path, stem: str) -> list[Path]:
    """One policy's records: ``<stem>_horizon.png`` (fixed tokens, tokens/s and Hz per horizon, one line
    per init, AR dashed) and ``<stem>_speed.png`` (min / mean / max tokens/s per decoder, like the paper's Fig. 4)."""
    plt = _pyplot()
    ours = list(records)
    ar = next(r for r in ours if r["method"] == "autoregressive")
    jacobi = [r for r in ours if r["method"] == "jacobi" and r.get("options", "-") == "-"]  # refiners: one horizon
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    panels = [
        ("fixed tokens", lambda r: r["fixed_tokens"] or 0.0),
        ("tokens/s (mean)", lambda r: r["tokens_per_s"]["mean"]),
        ("execution Hz", lambda r: r["hz"]),
    ]
    for ax, (name, value) in zip(axes, panels):
        for init in dict.fromkeys(r["init"] for r in jacobi):
            rows = sorted((r for r in jacobi if r["init"] == init), key=lambda r: r["horizon"])
            ax.plot([r["horizon"] for r in rows], [value(r) for r in rows], "o-", label=f"Jacobi, init={init}")
        ax.axhline(value(ar), color="k", ls="--", label="AR")
        ax.set_xlabel("decoding horizon n")
        ax.set_ylabel(name)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    paths = [atomic_save_figure(fig, out_dir / f"{stem}_horizon.png")]

    fig, ax = plt.subplots(figsize=(max(7, 0.9 * len(ours)), 5.5))
    means = [r["tokens_per_s"]["mean"] for r in ours]
    low = [r["tokens_per_s"]["mean"] - r["tokens_per_s"]["min"] for r in ours]
    high = [r["tokens_per_s"]["max"] - r["tokens_per_s"]["mean"] for r in ours]
    ax.bar(range(len(ours)), means, color=["tab:gray" if r["method"] != "jacobi" else "tab:blue" for r in ours])
    for i, r in enumerate(ours):
        color = "k" if r["exact"] else "tab:red"
        ax.errorbar([i], [means[i]], yerr=[[low[i]], [high[i]]], fmt="none", ecolor=color, capsize=5)
    ax.set_xticks(range(len(ours)), [r["label"] for r in ours], rotation=35, ha="right", fontsize=8)
    ax.set_ylabel("tokens/s: mean (bar), min-max (whisker)")
    ax.set_title("blue: Jacobi; grey: AR and transformers' decoders; a red whisker: tokens differ from AR", fontsize=9)
    fig.tight_layout()
    paths.append(atomic_save_figure(fig, out_dir / f"{stem}_speed.png"))
    return paths


def plot_pass_cost(report: dict[str, Any], path: Path) -> Path:
    """Cost of one pass relative to a one-token pass, per block size, one line per curve."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for name, curve in report["curves"].items():
        blocks = [int(b) for b in curve]
        ax.plot(blocks, [curve[str(b)] / curve["1"] for b in blocks], "o-", label=name)
    ax.set_xscale("log", base=2)
    ax.set_yscale("log", base=2)
    ax.set_xlabel("tokens in the pass (warm cache)")
    ax.set_ylabel("cost relative to a 1-token pass")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return atomic_save_figure(fig, path)
