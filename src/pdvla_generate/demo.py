"""``pdvla demo``: AR against Jacobi on built-in tiny models, checked token for token.

Random models converge late (they have no structure to predict), so the demo also runs a model
whose next token ignores its prefix: there Jacobi fixes the whole block in two passes.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

import torch

from .bench.generic import Setting, markdown_table, run_benchmark
from .machine import machine_info, pin_threads
from .tiny import ARCHITECTURES, build_tiny_model, constant_logits_model, tiny_inputs


def architectures(text: str) -> list[str]:
    """``--archs``: a comma-separated list of the tiny architectures, checked before anything is built."""
    names = [name for name in text.split(",") if name]
    unknown = [name for name in names if name not in ARCHITECTURES]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"unknown architecture(s) {unknown or [text]}; choose from {ARCHITECTURES}")
    return names


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="pdvla demo", description=__doc__)
    p.add_argument("--archs", type=architectures, default="llama,gpt2,llava", help="tiny architectures to check")
    p.add_argument("--max-new-tokens", type=int, default=37)
    p.add_argument("--prompts", type=int, default=3)
    args = p.parse_args(argv)
    pin_threads()
    torch.manual_seed(0)
    print(f"machine: {machine_info()}")
    models = {arch: build_tiny_model(arch) for arch in args.archs}
    models["constant-logits llama"] = constant_logits_model("llama")
    settings = [Setting("jacobi", h, "random") for h in (7, 16, args.max_new_tokens)]
    failures = []
    for name, model in models.items():
        prompts = [tiny_inputs(model, seed=s) for s in range(args.prompts)]
        rows = run_benchmark(model, prompts, settings, args.max_new_tokens, repeats=1, progress=False)
        print(f"\n## {name}\n\n{markdown_table(rows)}")
        failures += [f"{name} n={r['horizon']}" for r in rows if not r["exact"]]
    if failures:
        raise SystemExit(f"Jacobi output differs from greedy for: {failures}")
    print("\nEvery Jacobi output equals transformers' greedy generate, token for token.")


if __name__ == "__main__":
    main()
