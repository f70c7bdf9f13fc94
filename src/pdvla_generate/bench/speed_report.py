"""The replay benchmark's report: one contract record per decoder, the Markdown tables, the files.

``decoding_speed.json`` may hold other policies' records (pi0_fast's) and other model variants; writing
keeps them and replaces only this run's policy and variant.
"""

from __future__ import annotations

import json
import statistics
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..io import atomic_write_json, atomic_write_text
from .methods import Assisted, Decoder, Jacobi, PromptLookup
from .trials import Results

__all__ = ["POLICY_NAME", "horizon_table", "markdown_table", "ours", "summarise", "write_report"]

POLICY_NAME = "pdvla_small_vla"


def _spread(values: Sequence[float]) -> dict[str, float]:
    return {
        "min": min(values),
        "mean": statistics.mean(values),
        "median": statistics.median(values),
        "max": max(values),
    }


def _options(decoder: Decoder) -> str:
    if isinstance(decoder, Jacobi):
        return "-" if decoder.refine is None else f"refine={decoder.refine_name}"
    if isinstance(decoder, PromptLookup):
        return f"num_tokens={decoder.num_tokens},max_ngram={decoder.max_ngram}"
    if isinstance(decoder, Assisted):
        return f"draft={decoder.name}"
    return "-"


def summarise(results: Results, executed: int, repeats: int, variant: str = "base") -> list[dict[str, Any]]:
    """One contract record per decoder (see the benchmarks issue): speed spread, passes, Hz, exactness."""
    ar = results.trials["AR"]
    ar_ms = 1000.0 * statistics.median(t.seconds for t in ar)
    fast_ar = results.trials.get("AR compiled")
    fast_ar_ms = 1000.0 * statistics.median(t.seconds for t in fast_ar) if fast_ar else None
    records = []
    for decoder in results.decoders:
        trials = results.trials[decoder.label]
        ms = 1000.0 * statistics.median(t.seconds for t in trials)
        same = [t.tokens == a.tokens for t, a in zip(trials, ar)]
        windows = Counter(w for t in trials for w in t.windows)
        fixed = [t.fixed_tokens for t in trials if t.fixed_tokens is not None]
        records.append(
            {
                "policy": POLICY_NAME,
                "model_variant": variant,
                "method": decoder.method,
                "horizon": decoder.horizon,
                "init": decoder.init,
                "options": _options(decoder),
                "label": decoder.label,
                "tokens_per_s": _spread([len(t.tokens) / t.seconds for t in trials]),
                "forward_passes_per_chunk": statistics.mean(t.target_passes for t in trials),
                "draft_forward_passes_per_chunk": (
                    statistics.mean(t.draft_passes for t in trials) if decoder.draft_model() is not None else None
                ),
                "iterations": statistics.mean(statistics.mean(t.iterations) for t in trials),
                "fixed_tokens": statistics.mean(fixed) if fixed else None,
                "ms_per_chunk": ms,
                "hz": executed * 1000.0 / ms,
                "speedup_vs_ar": ar_ms / ms,
                "compiled": bool(getattr(decoder, "compiled", False)),
                "speedup_vs_compiled_ar": fast_ar_ms / ms if fast_ar_ms else None,
                "first_call_s": results.first_call_s.get(decoder.label),
                "exact": all(same),
                "exact_fraction": sum(same) / len(same),
                "malformed_fraction": sum(not t.valid for t in trials) / len(trials),
                "samples": len(trials) // repeats,
                "repeats": repeats,
                "pass_windows": {str(w): c / len(trials) for w, c in sorted(windows.items())},
            }
        )
    return records


def ours(records: Sequence[dict[str, Any]], variant: str | None = None) -> list[dict[str, Any]]:
    """The small VLA's records, of one model variant if given (the file may hold pi0_fast's too)."""
    mine = [r for r in records if r.get("policy", POLICY_NAME) == POLICY_NAME]
    return [r for r in mine if variant is None or r.get("model_variant", "base") == variant]


def _exact(record: dict[str, Any]) -> str:
    return "yes" if record["exact"] else f"no ({100 * record['exact_fraction']:.0f}% equal)"


def markdown_table(records: Sequence[dict[str, Any]]) -> str:
    compiled = any(r.get("compiled") for r in ours(records))
    extra = (" vs AR compiled | first call s |", "---|---|") if compiled else ("", "")
    head = (
        "| decoder | passes/chunk | draft passes | iterations/block | fixed tokens | ms/chunk | "
        f"tokens/s min / mean / max | Hz | vs AR |{extra[0]} exact |\n"
        f"|---|---|---|---|---|---|---|---|---|{extra[1]}---|\n"
    )

    def opt(value: float | None, fmt: str = ".2f") -> str:
        return "-" if value is None else format(value, fmt)

    body = "".join(
        f"| {r['label']} | {r['forward_passes_per_chunk']:.2f} | {opt(r['draft_forward_passes_per_chunk'], '.1f')} | "
        f"{r['iterations']:.2f} | {opt(r['fixed_tokens'])} | {r['ms_per_chunk']:.2f} | "
        f"{r['tokens_per_s']['min']:.0f} / {r['tokens_per_s']['mean']:.0f} / {r['tokens_per_s']['max']:.0f} | "
        f"{r['hz']:.1f} | {r['speedup_vs_ar']:.2f}x |{_compiled_cells(r) if compiled else ''} {_exact(r)} |\n"
        for r in ours(records)
    )
    return head + body


def _compiled_cells(record: dict[str, Any]) -> str:
    ratio, first = record.get("speedup_vs_compiled_ar"), record.get("first_call_s")
    return f" {'-' if ratio is None else f'{ratio:.2f}x'} | {'-' if first is None else f'{first:.1f}'} |"


def horizon_table(records: Sequence[dict[str, Any]], init: str = "random") -> str:
    """The paper's decoding-horizon table: horizon against fixed tokens, speed and Hz (one init)."""
    plain = [r for r in ours(records) if r.get("options", "-") == "-" and not r.get("compiled")]  # eager, unrefined
    rows = [r for r in plain if r["method"] == "autoregressive" or (r["method"] == "jacobi" and r["init"] == init)]
    head = "| horizon | fixed tokens | tokens/s (mean) | Hz | passes/chunk |\n|---|---|---|---|---|\n"
    body = "".join(
        f"| {'AR' if r['method'] == 'autoregressive' else r['horizon']} | {r['fixed_tokens'] or 0:.2f} | "
        f"{r['tokens_per_s']['mean']:.0f} | {r['hz']:.1f} | {r['forward_passes_per_chunk']:.2f} |\n"
        for r in rows
    )
    return head + body


def write_report(report: dict[str, Any], out: Path, variant: str = "base") -> list[Path]:
    """JSON, Markdown and the two PNGs, each written atomically. The file's records of other policies
    and other model variants are kept; the Markdown has one section per variant."""
    from .plots import plot_decoding_speed

    if out.exists():
        previous = json.loads(out.read_text()).get("runs", [])
        report["runs"] = [*report["runs"], *(r for r in previous if not ours([r], variant))]
    paths = [atomic_write_json(out, report)]
    text = f"Machine: {report['machine']}\n\nModel: {report['model']}\n"
    for name in dict.fromkeys(r.get("model_variant", "base") for r in ours(report["runs"])):
        rows = ours(report["runs"], name)
        text += f"\n## model_variant = {name}\n\n{markdown_table(rows)}\n"
        text += f"Decoding horizon (init=random, as in the paper):\n\n{horizon_table(rows)}"
    paths.append(atomic_write_text(out.with_suffix(".md"), text))
    stem = out.stem if variant == "base" else f"{out.stem}_{variant}"
    paths += plot_decoding_speed(ours(report["runs"], variant), out.parent, stem)
    return paths

