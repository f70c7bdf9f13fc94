"""``pdvla bench batches``: AR against Jacobi at several batch sizes, on replayed observations.

``lerobot-eval`` steps ``--eval.batch_size`` environments at once and a server for several robots
batches their observations, so the policy decodes a batch of chunks per call. Each call here is a
batch of distinct observations replayed from a recorded dataset; AR (transformers' greedy loop),
Jacobi with the batch committing jointly (what every row agrees on: the engine before per-row
progress), Jacobi row by row, and Jacobi with ``horizon="auto"`` decode the same batch in turn
(rotated order), after one untimed warm-up call per decoder and batch size (``first_call_s``: for
"auto" it holds the pass-cost measurement) and ``--auto-warmup`` more for "auto", which it uses to
time its table's choice and one token per pass at this batch size. Records: median seconds per call, the ratio to AR,
passes and tokens fed per call, and whether the tokens equal AR's on every call.
"""

from __future__ import annotations

import argparse
import statistics
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from ..io import atomic_write_json, atomic_write_text
from ..machine import machine_info, timed
from ..policies import checkpoint_path, display_path, load_vla
from ..sim.options import dataset_root
from ..width import measured_costs
from .replay import Observation, replay_observations
from .tables import markdown_rows, ratio, yes_no

__all__ = ["DECODERS", "main", "markdown_table", "run"]

DECODERS: dict[str, dict[str, Any]] = {
    "ar": {"decoding": "autoregressive"},
    "jacobi_joint": {"decoding": "jacobi", "per_row": False},
    "jacobi_rows": {"decoding": "jacobi"},
    "jacobi_auto": {"decoding": "jacobi", "horizon": "auto"},
}
COMPILED_AR = {"decoding": "autoregressive", "compile": True}  # --compiled-ar: the strongest AR, per batch size
COMPILED = {  # --compiled: the same decoders on Jacobi's fixed-shape path (``static``, ``static_rows``)
    "ar_compiled": COMPILED_AR,
    **{f"{name}_compiled": {**options, "compile": True} for name, options in DECODERS.items() if name != "ar"},
}


def _call(policy: Any, group: Sequence[Observation], options: dict[str, Any]) -> tuple[np.ndarray, dict, float]:
    images = [obs.images for obs in group]
    states = None if group[0].state is None else np.stack([obs.state for obs in group])
    texts = [o.instruction for o in group]
    options = {"seed": 0, "on_malformed": "constrained", **options}  # a malformed chunk: re-decoded under the grammar
    fn = lambda: policy.predict_action_chunks(images, texts, states, **options)  # noqa: E731
    (_, stats), seconds = timed(fn, policy.device)
    return np.asarray(stats["token_ids"]), stats, seconds


def _autos(decoders: dict[str, dict[str, Any]]) -> list[str]:
    return [name for name, options in decoders.items() if options.get("horizon") == "auto"]


def learn(policy: Any, observations: Sequence[Observation], calls: int, decoders: dict[str, dict[str, Any]]) -> float:
    """Each ``horizon="auto"`` decoder's first calls (one observation each): it tries every width once; returns
    their seconds."""
    return sum(
        _call(policy, [observations[c % len(observations)]], decoders[name])[2]
        for name in _autos(decoders)
        for c in range(calls)
    )


def run(
    policy: Any,
    observations: Sequence[Observation],
    batches: Sequence[int],
    calls: int,
    progress: bool = True,
    auto_warmup: int = 2,
    decoders: dict[str, dict[str, Any]] = DECODERS,
) -> list[dict[str, Any]]:
    """One record per (batch size, decoder); every decoder decodes the same ``calls`` batches, interleaved."""
    records = []
    total = sum(len(decoders) * (calls + 1) for _ in batches)
    bar = tqdm(total=total, desc="batches", disable=not progress)
    for batch in batches:
        groups = [[observations[(c * batch + i) % len(observations)] for i in range(batch)] for c in range(calls)]
        first = {}
        for name, options in decoders.items():  # warm-up: allocation, and "auto"'s pass-cost measurement
            first[name] = _call(policy, groups[0], options)[2]
            bar.update()
        for name in _autos(decoders):  # "auto" times a call at its table's width and one at one token per pass
            for c in range(auto_warmup):
                _call(policy, groups[(c + 1) % len(groups)], decoders[name])
        seconds: dict[str, list[float]] = {name: [] for name in decoders}
        passes: dict[str, list[int]] = {name: [] for name in decoders}
        fed: dict[str, list[int]] = {name: [] for name in decoders}
        widths: dict[str, list[int]] = {name: [] for name in decoders}
        same = {name: True for name in decoders}
        for c, group in enumerate(groups):
            names = list(decoders)
            names = names[c % len(names) :] + names[: c % len(names)]
            tokens = {}
            for name in names:
                tokens[name], stats, took = _call(policy, group, decoders[name])
                seconds[name].append(took)
                passes[name].append(stats["forward_passes"])
                fed[name].append(stats.get("tokens_fed", stats["batch_size"] * stats["forward_passes"]))
                widths[name].extend(stats.get("widths", []))
                bar.update()
            for name in names:
                same[name] &= tokens[name].shape == tokens["ar"].shape and bool((tokens[name] == tokens["ar"]).all())
        for name in decoders:
            ratios = [a / s for a, s in zip(seconds["ar"], seconds[name])]
            records.append(
                {
                    "batch_size": batch,
                    "decoder": name,
                    **{k: v for k, v in decoders[name].items()},
                    "calls": calls,
                    "median_s": statistics.median(seconds[name]),
                    "speedup_vs_ar": statistics.median(seconds["ar"]) / statistics.median(seconds[name]),
                    **_vs_compiled_ar(seconds, name),
                    "median_per_call_ratio": statistics.median(ratios),
                    "passes_per_call": statistics.mean(passes[name]),
                    "tokens_fed_per_call": statistics.mean(fed[name]),
                    "widths": dict(zip(*np.unique(widths[name], return_counts=True))) if widths[name] else {},
                    "same_tokens_as_ar": same[name],
                    "first_call_s": first[name],
                }
            )
    bar.close()
    for record in records:
        record["widths"] = {str(int(k)): int(v) for k, v in record["widths"].items()}
    return records


def _vs_compiled_ar(seconds: dict[str, list[float]], name: str) -> dict[str, float]:
    """The ratio to transformers' compiled static-cache AR, when it was measured too."""
    if "ar_compiled" not in seconds:
        return {}
    return {"speedup_vs_compiled_ar": statistics.median(seconds["ar_compiled"]) / statistics.median(seconds[name])}


HEADER = (
    "batch",
    "decoder",
    "median s/call",
    "vs AR",
    "per-call ratio",
    "passes/call",
    "tokens fed/call",
    "same as AR",
)


def markdown_table(records: Sequence[dict[str, Any]]) -> str:
    return markdown_rows(
        HEADER,
        (
            [str(r["batch_size"]), r["decoder"], f"{r['median_s']:.4f}", ratio(r["speedup_vs_ar"])]
            + [ratio(r["median_per_call_ratio"]), f"{r['passes_per_call']:.1f}", f"{r['tokens_fed_per_call']:.0f}"]
            + [yes_no(r["same_tokens_as_ar"])]
            for r in records
        ),
    )


def plot(records: Sequence[dict[str, Any]], path: Path, title: str = "") -> Path:
    from .plots import _pyplot

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for name in dict.fromkeys(r["decoder"] for r in records):
        rows = [r for r in records if r["decoder"] == name]
        ax.plot([r["batch_size"] for r in rows], [r["speedup_vs_ar"] for r in rows], marker="o", label=name)
    ax.axhline(1.0, color="grey", lw=0.8, ls="--")
    ax.set_xscale("log", base=2)
    sizes = sorted({r["batch_size"] for r in records})
    ax.set_xticks(sizes, [str(b) for b in sizes])
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("batch size (observations per call)")
    ax.set_ylabel("speed-up over AR (median s/call)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    tmp.replace(path)
    return path


def batch_sizes(text: str) -> list[int]:
    """Batch sizes (``--batches``, ``--batch-sizes``): comma-separated positive integers."""
    try:
        sizes = [int(b) for b in text.split(",")]
    except ValueError:
        sizes = []
    if not sizes or any(b < 1 for b in sizes):
        raise argparse.ArgumentTypeError(f"batch sizes must be comma-separated positive integers, got {text!r}")
    return sizes


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="pdvla bench batches", description=__doc__.splitlines()[0])
    p.add_argument("--policy", type=Path, default=checkpoint_path("so101_pdvla_dagger"))
    p.add_argument("--dataset", type=dataset_root, default="data/so101_bench", help="recorded LeRobotDataset")
    p.add_argument("--batches", type=batch_sizes, default="1,4,16,32,50", help="batch sizes, comma-separated")
    p.add_argument("--calls", type=int, default=3, help="timed calls per batch size and decoder")
    p.add_argument("--learn", type=int, default=8, help='untimed batch-1 calls that let horizon="auto" try each width')
    p.add_argument("--auto-warmup", type=int, default=2, help='untimed "auto" calls per batch size after the first')
    p.add_argument(
        "--compiled-ar", action="store_true", help="also AR on transformers' static cache with a compiled forward"
    )
    p.add_argument("--compiled", action="store_true", help="also every decoder compiled (implies --compiled-ar)")
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--per-episode", type=int, default=8)
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/batches_so101.json"))
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.calls < 1:
        p.error("--calls must be positive")
    return args


def main(argv: Sequence[str] | None = None) -> list[dict[str, Any]]:
    args = parse_args(argv)
    policy, state_keys, camera_keys = load_vla(args.policy)
    root = args.dataset
    observations = replay_observations(
        root,
        policy.config.chunk_size,
        state_keys,
        camera_keys,
        args.episodes,
        args.per_episode,
        policy.config.chunk_size,
    )
    with torch.no_grad():
        decoders = dict(DECODERS)
        if args.compiled or args.compiled_ar:
            decoders.update(COMPILED if args.compiled else {"ar_compiled": COMPILED_AR})
        learn_s = learn(policy, observations, args.learn, decoders)
        records = run(policy, observations, args.batches, args.calls, not args.no_progress, args.auto_warmup, decoders)
    costs = measured_costs(policy.model)  # what a pass costs against the tokens it feeds, per batch size and path
    report = {
        "benchmark": "pdvla bench batches",
        "machine": machine_info(),
        "policy": display_path(args.policy),
        "dataset": display_path(root),
        "observations": len(observations),
        "new_tokens": policy.chunk_format.n_action_tokens + 1,
        "auto_learning": {"calls": args.learn, "seconds": learn_s, "warmup_calls_per_batch": args.auto_warmup},
        "records": records,
        "pass_costs": costs,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out, report)
    table = markdown_table(records)
    atomic_write_text(args.out.with_suffix(".md"), f"# {report['benchmark']}: {report['policy']}\n\n{table}")
    plot(records, args.out.with_suffix(".png"), f"{report['policy']}, {report['new_tokens']} tokens per chunk")
    print(table)
    return records
