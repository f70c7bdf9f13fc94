"""``pdvla bench pi0_fast``: LeRobot pi0_fast's own greedy loop against the Jacobi adapter, per action chunk.

Both decode the same observations on the same random, reduced pi0_fast (``lerobot.pi0_fast_tiny``); each
record says whether the tokens equal the loop's, how many forward passes followed the prefill and how
long ``sample_actions_fast_kv_cache`` (prefill + token loop, the part the adapter replaces) took. The
records (``"policy": "pi0_fast"``) replace earlier pi0_fast records in ``decoding_speed.json`` and leave
every other record as it was. A random model converges about as slowly as AR; its numbers say nothing
about a trained pi0_fast, whose chunks are far more predictable.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import torch

from ..io import atomic_write_json
from ..machine import machine_info, timed

__all__ = ["CAVEAT", "POLICY", "main", "merge_records", "parse_args"]

POLICY = "pi0_fast"
CAVEAT = (
    "random, reduced pi0_fast (2 layers, width 32, PaliGemma's 257,152-token vocabulary): Jacobi converges "
    "about as slowly as AR on random weights, so passes and times say nothing about a trained pi0_fast"
)


def merge_records(existing: dict[str, Any] | None, records: list[dict[str, Any]]) -> dict[str, Any]:
    """``existing`` with its pi0_fast records replaced by ``records``; a new report when there is none."""
    if existing is None:
        return {"machine": machine_info(), "runs": records}
    kept = [r for r in existing.get("runs", []) if r.get("policy") != POLICY]
    return {**existing, "runs": kept + records}


@contextlib.contextmanager
def counting_passes(policy: Any) -> Iterator[list[int]]:
    """Count forward passes through the language model (its first decoder layer runs once per pass)."""
    count = [0]
    layer = policy.model.paligemma_with_expert.paligemma.model.language_model.layers[0]
    handle = layer.register_forward_hook(lambda *_: count.__setitem__(0, count[0] + 1))
    try:
        yield count
    finally:
        handle.remove()


def decode_once(policy: Any, inputs: tuple, steps: int) -> tuple[torch.LongTensor, float, int]:
    """Tokens, seconds and passes after the prefill for one chunk with the policy's current decoder."""
    with counting_passes(policy) as count:
        tokens, seconds = timed(
            lambda: policy.model.sample_actions_fast_kv_cache(*inputs, max_decoding_steps=steps), torch.device("cpu")
        )
    return tokens, seconds, count[0] - 1


def measure(policy: Any, observations: list[tuple], steps: int, repeats: int) -> list[tuple]:
    """Per observation: the tokens, the median seconds over ``repeats`` and the passes."""
    results = []
    for inputs in observations:
        runs = [decode_once(policy, inputs, steps) for _ in range(repeats)]
        results.append((runs[0][0], statistics.median(r[1] for r in runs), runs[0][2]))
    return results


def record(
    method: str, horizon: int | None, results: list[tuple], reference: list[torch.LongTensor], steps: int
) -> dict[str, Any]:
    """One benchmark record: means over observations."""
    return {
        "policy": POLICY,
        "method": method,
        "horizon": horizon,
        "init": "random" if method == "jacobi" else "-",
        "exact": all(torch.equal(r[0], ref) for r, ref in zip(results, reference, strict=True)),
        "forward_passes_per_chunk": statistics.mean(r[2] for r in results),
        "ms_per_chunk": 1000 * statistics.mean(r[1] for r in results),
        "tokens_per_chunk": statistics.mean(_length(r[0]) for r in results),
        "observations": len(results),
        "max_decoding_steps": steps,
        "timed": "sample_actions_fast_kv_cache (prefill + token loop), median over repeats, batch 1",
        "machine": machine_info(),
        "caveat": CAVEAT,
    }


def _length(tokens: torch.LongTensor) -> int:
    """Tokens the loop generated before the batch-wide stop (the buffer is zero-filled after it)."""
    nonzero = (tokens != 0).any(dim=0).nonzero()
    return int(nonzero.max()) + 1 if nonzero.numel() else 0


def run(args: argparse.Namespace) -> list[dict[str, Any]]:
    from ..lerobot.pi0_fast import enable_jacobi, sampler_inputs
    from ..lerobot.pi0_fast_tiny import build_tiny_pi0_fast, random_batch

    with tempfile.TemporaryDirectory() as folder:
        policy = build_tiny_pi0_fast(Path(folder), max_decoding_steps=args.max_decoding_steps, end_bias=args.end_bias)
    observations = [sampler_inputs(policy, random_batch(policy, 1, seed)) for seed in range(args.observations)]
    steps = args.max_decoding_steps
    enable_jacobi(policy, decoding="autoregressive")
    decode_once(policy, observations[0], steps)
    own = measure(policy, observations, steps, args.repeats)
    reference = [r[0] for r in own]
    records = [record("autoregressive", None, own, reference, steps)]
    for horizon in args.horizons:
        enable_jacobi(policy, horizon=horizon, seed=0)
        records.append(record("jacobi", horizon, measure(policy, observations, steps, args.repeats), reference, steps))
    enable_jacobi(policy, decoding="autoregressive")
    return records


def _horizons(text: str) -> list[int | None]:
    return [None if part.strip() == "all" else int(part) for part in text.split(",") if part.strip()]


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="pdvla bench pi0_fast", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/decoding_speed.json"))
    parser.add_argument("--horizons", type=_horizons, default=_horizons("4,8,16,all"), help='e.g. "4,8,all"')
    parser.add_argument("--observations", type=int, default=6)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--max-decoding-steps", type=int, default=32)
    parser.add_argument("--end-bias", type=float, default=4.0, help='how likely the random model emits "|"')
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> list[dict[str, Any]]:
    args = parse_args(argv)
    records = run(args)
    existing = json.loads(args.out.read_text()) if args.out.exists() else None
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out, merge_records(existing, records))
    for r in records:
        print(
            f"{r['method']:>14} horizon={r['horizon']!s:>4} exact={r['exact']} "
            f"passes/chunk={r['forward_passes_per_chunk']:.1f} ms/chunk={r['ms_per_chunk']:.1f}"
        )
    return records
