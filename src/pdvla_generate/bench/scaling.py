"""``pdvla bench scaling``: the cost of one forward pass as the block grows, and what it means at 7B.

Jacobi trades sequential passes for wider ones. Whether that saves time depends on how the cost of
a pass grows with the tokens it reads on a warm cache: flat while the weights' memory traffic
dominates (a large model on a GPU), linear once arithmetic does (a small model, or any model on
a CPU). This module measures that curve on the trained VLA and on Llama-2-7B-shaped layers on this
machine, models it for a GPU with a stated roofline, and combines each curve with the per-pass
window sizes measured by ``pdvla bench`` into a projected speed-up.
"""

from __future__ import annotations

import argparse
import json
import statistics
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from ..cache import rollback
from ..compat import cache_key
from ..io import atomic_write_json, atomic_write_text
from ..machine import machine_info, timed
from ..policies import display_path, load_vla

__all__ = [
    "Roofline",
    "pass_cost",
    "interpolate",
    "chunk_cost",
    "projected_speedups",
    "llama_7b_shaped",
    "main",
]

BLOCKS = (1, 2, 4, 8, 16, 32, 64, 128)


def interpolate(cost: Mapping[int, float], width: float) -> float:
    """Cost of a pass of ``width`` tokens, piecewise linear between the measured block sizes."""
    sizes = sorted(cost)
    return float(np.interp(width, sizes, [cost[s] for s in sizes]))


def chunk_cost(pass_windows: Mapping[str | int, float], cost: Mapping[int, float]) -> float:
    """Decoding cost of one chunk (prefill excluded): passes per window size times the cost of each."""
    return sum(count * interpolate(cost, int(width)) for width, count in pass_windows.items())


def projected_speedups(records: Sequence[dict[str, Any]], cost: Mapping[int, float]) -> dict[str, float]:
    """AR's decoding cost over each Jacobi setting's, for one pass-cost curve (label -> speed-up).

    Each model variant is compared with its own AR record; non-base variants get ``[variant]`` in the label.
    """
    decoders = ("autoregressive", "jacobi")
    out: dict[str, float] = {}
    for variant in dict.fromkeys(r.get("model_variant", "base") for r in records):
        rows = [r for r in records if r.get("model_variant", "base") == variant]
        by_label = {r["label"]: r for r in rows if r.get("pass_windows") and r["method"] in decoders}
        if "AR" not in by_label:
            raise ValueError(f"the decoding-speed records of variant {variant!r} hold no AR record to compare with")
        ar_cost = chunk_cost(by_label["AR"]["pass_windows"], cost)
        suffix = "" if variant == "base" else f" [{variant}]"
        out.update({label + suffix: ar_cost / chunk_cost(r["pass_windows"], cost) for label, r in by_label.items()})
    return out


@dataclass(frozen=True)
class Roofline:
    """A memory/compute roofline for one decoder pass of a dense transformer (a model, not a measurement).

    Defaults: a 7B Llama in bf16 on one H100 SXM (3.35 TB/s HBM, 989 TFLOP/s dense bf16), at 70 % of
    the bandwidth and 50 % of the compute that kernels reach in practice, plus a fixed launch overhead.
    """

    parameters: float = 6.74e9
    bytes_per_parameter: float = 2.0
    bandwidth: float = 3.35e12 * 0.7
    flops: float = 989e12 * 0.5
    overhead_s: float = 2e-3
    name: str = "Llama-2-7B bf16 on H100 (roofline)"

    def seconds(self, tokens: int) -> float:
        memory = self.parameters * self.bytes_per_parameter / self.bandwidth
        compute = 2.0 * self.parameters * tokens / self.flops
        return max(memory, compute) + self.overhead_s


def llama_7b_shaped(layers: int, vocab_size: int = 32000) -> torch.nn.Module:
    """A randomly initialised LlamaForCausalLM with Llama-2-7B widths and ``layers`` decoder layers."""
    from transformers import LlamaConfig, LlamaForCausalLM

    config = LlamaConfig(
        vocab_size=vocab_size,
        hidden_size=4096,
        intermediate_size=11008,
        num_hidden_layers=layers,
        num_attention_heads=32,
        num_key_value_heads=32,
        max_position_embeddings=2048,
    )
    return LlamaForCausalLM(config).eval()


def pass_cost(
    forward: Callable[[torch.LongTensor, Any], Any],
    prefix: torch.LongTensor,
    vocab_size: int,
    blocks: Sequence[int] = BLOCKS,
    repeats: int = 3,
    device: torch.device | None = None,
    progress: bool = True,
) -> dict[int, float]:
    """Median seconds of one forward pass of ``b`` tokens per row on a warm cache of ``prefix`` (its rows: the
    batch), per block size."""
    from transformers import DynamicCache

    device = device or prefix.device
    cache = DynamicCache()
    with torch.no_grad():
        forward(prefix, cache)
        past = prefix.shape[1]
        generator = torch.Generator().manual_seed(0)
        times: dict[int, list[float]] = {b: [] for b in blocks}
        for _ in tqdm(range(repeats + 1), desc="pass cost", disable=not progress):
            for b in blocks:
                ids = torch.randint(vocab_size, (prefix.shape[0], b), generator=generator).to(device)
                _, seconds = timed(lambda ids=ids: forward(ids, cache), device)
                times[b].append(seconds)
                rollback(cache, past + b, past)
    return {b: statistics.median(t[1:]) for b, t in times.items()}  # the first round warms up


def _causal_lm_forward(model: torch.nn.Module) -> Callable[[torch.LongTensor, Any], Any]:
    def forward(ids: torch.LongTensor, cache: Any) -> Any:
        return model(input_ids=ids, use_cache=True, logits_to_keep=0, **{cache_key({}): cache})

    return forward


def _vla_curve(policy_path: Path, blocks: Sequence[int], repeats: int, progress: bool) -> tuple[dict[int, float], int]:
    """The trained VLA's language model on a warm cache of its real prompt length (image + text tokens)."""
    policy, _, _ = load_vla(policy_path)
    images = [[np.zeros((64, 64, 3), np.uint8)] * policy.config.num_images]
    states = np.zeros((1, policy.config.state_dim)) if policy.config.state_dim else None
    prompt = policy.processor(images, ["pick up the block"], states)
    length = int(prompt["input_ids"].shape[1])
    prefix = torch.randint(policy.config.vocab_size, (1, length))
    lm = policy.model.model.language_model if hasattr(policy.model.model, "language_model") else policy.model
    head = policy.model.lm_head

    def forward(ids: torch.LongTensor, cache: Any) -> Any:
        hidden = lm(input_ids=ids, use_cache=True, **{cache_key({}): cache}).last_hidden_state
        return head(hidden)

    return pass_cost(forward, prefix, policy.config.vocab_size, blocks, repeats, progress=progress), length


def _seven_b_curve(prefix_length: int, blocks: Sequence[int], repeats: int, progress: bool) -> dict[str, Any]:
    """Llama-2-7B on this machine, from one- and two-layer models: cost(7B) = rest + 32 x one layer."""
    curves = {}
    for layers in (1, 2):
        model = llama_7b_shaped(layers)
        prefix = torch.randint(32000, (1, prefix_length))
        curves[layers] = pass_cost(_causal_lm_forward(model), prefix, 32000, blocks, repeats, progress=progress)
        del model
    layer = {b: max(curves[2][b] - curves[1][b], 0.0) for b in blocks}
    rest = {b: max(curves[1][b] - layer[b], 0.0) for b in blocks}
    full = {b: rest[b] + 32 * layer[b] for b in blocks}
    return {"one_layer": curves[1], "two_layers": curves[2], "per_layer": layer, "llama_7b": full}


def _str_keys(curve: Mapping[int, float]) -> dict[str, float]:
    return {str(b): s for b, s in curve.items()}


def markdown(report: dict[str, Any]) -> str:
    curves = report["curves"]
    names = list(curves)
    head = "| block | " + " | ".join(f"{n} ms (x 1-token)" for n in names) + " |\n|---|" + "---|" * len(names) + "\n"
    rows = ""
    for b in report["blocks"]:
        cells = [f"{1000 * curves[n][str(b)]:.2f} ({curves[n][str(b)] / curves[n]['1']:.2f}x)" for n in names]
        rows += f"| {b} | " + " | ".join(cells) + " |\n"
    text = head + rows
    if report.get("projection"):
        names = list(report["projection"])
        labels = list(next(iter(report["projection"].values())))
        text += "\nProjected decoding speed-up over AR (prefill excluded), from the passes measured on our VLA:\n\n"
        text += "| setting | " + " | ".join(names) + " |\n|---|" + "---|" * len(names) + "\n"
        for label in labels:
            text += f"| {label} | " + " | ".join(f"{report['projection'][n][label]:.2f}x" for n in names) + " |\n"
    text += "\nAssumptions:\n\n" + "".join(f"- {a}\n" for a in report["assumptions"])
    return text


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    from .vla import SHIPPED

    p = argparse.ArgumentParser(prog="pdvla bench scaling", description=__doc__)
    p.add_argument("--policy", type=Path, default=SHIPPED)
    p.add_argument("--blocks", default=",".join(map(str, BLOCKS)))
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--seven-b-prefix", type=int, default=280, help="prompt tokens of a 7B VLA (OpenVLA: 256 + text)")
    p.add_argument("--skip-7b", action="store_true", help="skip the Llama-2-7B-shaped layers (2.7 GB, minutes)")
    p.add_argument("--speed", type=Path, default=Path("benchmarks/results/decoding_speed.json"))
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/pass_cost.json"))
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    blocks = [int(b) for b in args.blocks.split(",") if b]
    if 1 not in blocks:
        raise SystemExit("--blocks must include 1: every ratio is to a one-token pass")
    progress = not args.no_progress
    vla_cost, prompt_length = _vla_curve(args.policy, blocks, args.repeats, progress)
    curves: dict[str, dict[int, float]] = {"small_vla_cpu": vla_cost}
    assumptions = [
        f"small_vla_cpu: the trained VLA's language model and LM head ({display_path(args.policy)}), measured on a "
        f"warm cache of its {prompt_length}-token prompt; median of {args.repeats} rounds",
    ]
    seven_b = None
    if not args.skip_7b:
        seven_b = _seven_b_curve(args.seven_b_prefix, blocks, max(2, args.repeats // 2), progress)
        curves["llama7b_cpu"] = seven_b["llama_7b"]
        assumptions.append(
            f"llama7b_cpu: Llama-2-7B widths (hidden 4096, MLP 11008, 32 heads, vocab 32000) in float32 on this "
            f"CPU, warm cache of {args.seven_b_prefix} tokens; cost = (1-layer model - per-layer) + 32 x per-layer, "
            "per-layer = 2-layer model - 1-layer model (random weights: cost does not depend on them)"
        )
    roofline = Roofline()
    curves["llama7b_h100_roofline"] = {b: roofline.seconds(b) for b in blocks}
    assumptions.append(f"llama7b_h100_roofline: a model, not a measurement (no GPU was lent): {asdict(roofline)}")
    assumptions.append(
        "projection: the Jacobi pass windows and counts measured on our trained VLA are assumed to carry over to a "
        "7B VLA with the same chunk format (the paper's LLaVA-VLA converges similarly: 8.75 fixed tokens of 37)"
    )
    projection = {}
    if args.speed.exists():
        records = [r for r in json.loads(args.speed.read_text())["runs"] if r.get("pass_windows")]
        projection = {name: projected_speedups(records, cost) for name, cost in curves.items()}
    report = {
        "machine": machine_info(),
        "blocks": blocks,
        "curves": {n: _str_keys(c) for n, c in curves.items()},
        "seven_b_parts": None if seven_b is None else {k: _str_keys(v) for k, v in seven_b.items()},
        "projection": projection,
        "assumptions": assumptions,
    }
    atomic_write_json(args.out, report)
    atomic_write_text(args.out.with_suffix(".md"), f"Machine: {report['machine']}\n\n{markdown(report)}")
    from .plots import plot_pass_cost

    plot_pass_cost(report, args.out.with_suffix(".png"))
    print(markdown(report))
    return report
