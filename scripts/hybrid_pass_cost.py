"""What a Jacobi pass costs on a hybrid (linear + full attention) model against an attention-only one.

    OMP_NUM_THREADS=1 taskset -c 0 .venv/bin/python scripts/hybrid_pass_cost.py   # transformers >= 5.27

Two randomly initialised models of the same widths (Qwen3, attention only; Qwen3.5, gated delta-net linear
attention in every other layer), a 64-token prompt, 33 new tokens, interleaved repeats. Per model: AR, Jacobi
at horizon 1 (the loop's own cost per pass, plus, for the hybrid, recording the per-token recurrent states),
and Jacobi with the greedy answer as the guess at horizon 32 (one pass of 32 tokens: what a window costs).
Every output is checked against AR. Writes ``benchmarks/results/hybrid_pass_cost.{json,md}``.
"""

from __future__ import annotations

import statistics
import time
import warnings
from pathlib import Path

import torch
import transformers

import pdvla_generate as pg
from pdvla_generate.bench.tables import markdown_rows
from pdvla_generate.io import atomic_write_json, atomic_write_text
from pdvla_generate.machine import machine_info, pin_threads

WIDTHS = dict(vocab_size=512, hidden_size=256, num_hidden_layers=4, num_attention_heads=4, num_key_value_heads=2,
              head_dim=64, intermediate_size=512)  # fmt: skip
LINEAR = dict(linear_num_value_heads=4, linear_num_key_heads=2, linear_key_head_dim=64, linear_value_head_dim=64,
              linear_conv_kernel_dim=4, full_attention_interval=2)  # fmt: skip
NEW, REPEATS = 33, 7


def models() -> dict[str, torch.nn.Module]:
    torch.manual_seed(0)
    return {
        "Qwen3 (attention only)": transformers.Qwen3ForCausalLM(transformers.Qwen3Config(**WIDTHS)),
        "Qwen3.5 (linear + full attention)": transformers.Qwen3_5ForCausalLM(
            transformers.Qwen3_5TextConfig(**WIDTHS, **LINEAR)
        ),
    }


def measure(model: torch.nn.Module) -> dict[str, float]:
    ids = torch.randint(3, WIDTHS["vocab_size"], (1, 64), generator=torch.Generator().manual_seed(0))
    kwargs = dict(input_ids=ids, max_new_tokens=NEW, min_new_tokens=NEW, do_sample=False)
    ar = model.generate(**kwargs)
    runs = {
        "ar": {},
        "jacobi_h1": {"decoding": "jacobi", "horizon": 1},
        "one_pass_of_32": {"decoding": "jacobi", "horizon": 32, "init": ar[:, 64:]},
    }
    times: dict[str, list[float]] = {name: [] for name in runs}
    for repeat in range(REPEATS):
        for name, options in runs.items():
            start = time.perf_counter()
            out = model.generate(**kwargs, **options)
            if repeat:
                times[name].append(time.perf_counter() - start)
            if not torch.equal(out, ar):
                raise AssertionError(f"{name} differs from AR")
    ms = {name: statistics.median(values) * 1000 for name, values in times.items()}
    return {**{f"{k}_ms": v for k, v in ms.items()}, "h1_vs_ar": ms["jacobi_h1"] / ms["ar"],
            "one_pass_vs_ar": ms["one_pass_of_32"] / ms["ar"]}  # fmt: skip


def main() -> None:
    pin_threads()
    warnings.simplefilter("ignore")
    records = {}
    with torch.no_grad():
        for name, model in models().items():
            records[name] = measure(pg.enable(model.eval()))
    out = Path("benchmarks/results/hybrid_pass_cost.json")
    atomic_write_json(out, {"machine": machine_info(), "new_tokens": NEW, "prompt": 64, "records": records})
    header = ("model", "AR ms", "Jacobi h=1 ms (vs AR)", "one 32-token pass ms (vs AR)")
    rows = [
        [
            name,
            f"{r['ar_ms']:.1f}",
            f"{r['jacobi_h1_ms']:.1f} ({r['h1_vs_ar']:.2f}x)",
            f"{r['one_pass_of_32_ms']:.1f} ({r['one_pass_vs_ar']:.2f}x)",
        ]  # fmt: skip
        for name, r in records.items()
    ]
    table = markdown_rows(header, rows)
    atomic_write_text(out.with_suffix(".md"), f"transformers {transformers.__version__}\n\n{table}")
    print(table)


if __name__ == "__main__":
    main()
