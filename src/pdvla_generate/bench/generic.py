"""``pdvla bench model``: AR against Jacobi on any causal LM (or a tiny built-in one) and synthetic prompts.

Speed on a shared CPU is noisy, so every setting runs on the same prompts interleaved with AR,
and the report gives medians and ratios to AR rather than absolute claims.
"""

from __future__ import annotations

import argparse
import os
import statistics
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from tqdm.auto import tqdm

from ..api import enable
from ..io import atomic_write_json, atomic_write_text
from ..machine import machine_info, timed

__all__ = ["Setting", "run_benchmark", "markdown_table", "main"]


@dataclass(frozen=True)
class Setting:
    method: str  # "autoregressive" | "jacobi"
    horizon: int | None = None
    init: str = "-"

    @property
    def label(self) -> str:
        return "AR" if self.method == "autoregressive" else f"jacobi n={self.horizon} init={self.init}"


@dataclass
class Measurements:
    ms: list[float] = field(default_factory=list)
    tokens: list[int] = field(default_factory=list)
    passes: list[int] = field(default_factory=list)
    iterations: list[float] = field(default_factory=list)
    fixed: list[int] = field(default_factory=list)
    sequences: list[torch.Tensor] = field(default_factory=list)


def _one_call(model: Any, prompt: dict, setting: Setting, max_new_tokens: int, gen_kwargs: dict, seed: int) -> tuple:
    kwargs = dict(max_new_tokens=max_new_tokens, do_sample=False, return_dict_in_generate=True, **gen_kwargs)
    if setting.method == "jacobi":
        kwargs.update(decoding="jacobi", horizon=setting.horizon, init=setting.init, seed=seed)
    out, seconds = timed(lambda: model.generate(**prompt, **kwargs), model.device)
    return out, seconds * 1000.0


def run_benchmark(
    model: Any,
    prompts: Sequence[dict],
    settings: Iterable[Setting],
    max_new_tokens: int,
    repeats: int = 3,
    warmup: int = 1,
    gen_kwargs: dict | None = None,
    progress: bool = True,
) -> list[dict]:
    """Median timings and pass counts per setting; ``exact`` says whether every output equals AR's."""
    enable(model)
    gen_kwargs = dict(gen_kwargs or {})
    settings = [Setting("autoregressive"), *[s for s in settings if s.method != "autoregressive"]]
    results = {s: Measurements() for s in settings}
    for prompt in prompts[:warmup]:
        for s in settings:
            _one_call(model, prompt, s, max_new_tokens, gen_kwargs, seed=0)
    total = len(prompts) * repeats * len(settings)
    with tqdm(total=total, desc="benchmark", disable=not progress) as bar:
        for index, prompt in enumerate(prompts):
            prompt_length = prompt["input_ids"].shape[1] if "input_ids" in prompt else 0
            for rep in range(repeats):
                for s in settings:  # interleaved, so drifts in machine load hit every setting alike
                    out, ms = _one_call(model, prompt, s, max_new_tokens, gen_kwargs, seed=index * 1000 + rep)
                    m = results[s]
                    m.ms.append(ms)
                    new = out.sequences.shape[1] - prompt_length
                    m.tokens.append(new * out.sequences.shape[0])
                    stats = getattr(out, "jacobi", None)
                    m.passes.append(stats.forward_passes if stats else max(0, new - 1))
                    m.iterations.append(statistics.mean(stats.iterations) if stats and stats.iterations else 0.0)
                    m.fixed.append(stats.fixed_tokens if stats else 0)
                    if rep == 0:
                        m.sequences.append(out.sequences)
                    bar.update()
    return _summarise(settings, results)


def _summarise(settings: list[Setting], results: dict[Setting, Measurements]) -> list[dict]:
    ar = results[settings[0]]
    ar_ms = statistics.median(ar.ms)
    rows = []
    for s in settings:
        m = results[s]
        speeds = [1000.0 * t / ms for t, ms in zip(m.tokens, m.ms)]
        ms = statistics.median(m.ms)
        rows.append(
            {
                "method": s.method,
                "horizon": s.horizon,
                "init": s.init,
                "tokens_per_s": {
                    "min": min(speeds),
                    "mean": statistics.mean(speeds),
                    "median": statistics.median(speeds),
                    "max": max(speeds),
                },
                "forward_passes_per_call": statistics.median(m.passes),
                "iterations": statistics.median(m.iterations),
                "fixed_tokens": statistics.median(m.fixed),
                "ms_per_call": ms,
                "calls_per_s": 1000.0 / ms,
                "ratio_to_ar_time": ms / ar_ms,
                "speedup_vs_ar": ar_ms / ms,
                "exact": all(torch.equal(a, b) for a, b in zip(ar.sequences, m.sequences)),
                "samples": len(m.ms),
            }
        )
    return rows


def markdown_table(rows: list[dict]) -> str:
    head = (
        "| method | horizon | init | passes/call | iterations/block | fixed tokens | ms/call | "
        "tokens/s (median) | speed-up vs AR | exact |\n|---|---|---|---|---|---|---|---|---|---|\n"
    )
    body = "".join(
        f"| {r['method']} | {r['horizon'] or '-'} | {r['init']} | {r['forward_passes_per_call']:.1f} | "
        f"{r['iterations']:.1f} | {r['fixed_tokens']:.1f} | {r['ms_per_call']:.2f} | "
        f"{r['tokens_per_s']['median']:.0f} | {r['speedup_vs_ar']:.2f}x | {'yes' if r['exact'] else 'NO'} |\n"
        for r in rows
    )
    return head + body


def _load_model(spec: str, dtype: torch.dtype) -> Any:
    if spec.startswith("tiny:"):
        from ..tiny import build_tiny_model

        return build_tiny_model(spec.split(":", 1)[1], dtype=dtype)
    if not os.path.isdir(spec):
        raise SystemExit(f"--model {spec!r}: give a local model folder or tiny:<arch> (nothing is downloaded)")
    from transformers import AutoModelForCausalLM

    return AutoModelForCausalLM.from_pretrained(spec, dtype=dtype).eval()


def _prompts(model: Any, n: int, prompt_len: int, seed: int) -> list[dict]:
    from ..tiny import tiny_inputs

    return [tiny_inputs(model, prompt_len=prompt_len, seed=seed + i) for i in range(n)]


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="pdvla bench model", description=__doc__)
    p.add_argument("--model", default="tiny:llama", help="local model folder or tiny:<arch> (default tiny:llama)")
    p.add_argument("--horizons", default="7,16,37", help="comma-separated Jacobi block sizes")
    p.add_argument("--inits", default="random,pad,repeat", help="comma-separated initial guesses")
    p.add_argument("--max-new-tokens", type=int, default=37)
    p.add_argument("--num-prompts", type=int, default=8)
    p.add_argument("--prompt-len", type=int, default=16)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dtype", default="float32", choices=["float32", "float64", "bfloat16", "float16"])
    p.add_argument("--out", default="benchmarks/results/decoding_speed_tiny.json")
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> list[dict]:
    args = parse_args(argv)
    torch.manual_seed(args.seed)
    model = _load_model(args.model, getattr(torch, args.dtype))
    settings = [
        Setting("jacobi", int(h), init) for h in args.horizons.split(",") if h for init in args.inits.split(",") if init
    ]
    prompts = _prompts(model, args.num_prompts, args.prompt_len, args.seed)
    rows = run_benchmark(
        model, prompts, settings, args.max_new_tokens, repeats=args.repeats, progress=not args.no_progress
    )
    report = {"machine": machine_info(), "model": args.model, "max_new_tokens": args.max_new_tokens, "runs": rows}
    atomic_write_json(args.out, report)
    table = markdown_table(rows)
    atomic_write_text(os.path.splitext(args.out)[0] + ".md", f"Machine: {report['machine']}\n\n{table}")
    print(table)
    return rows
