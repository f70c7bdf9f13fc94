"""``pdvla bench gpu``: the one-shot accelerator benchmark behind ``benchmarks/gpu.sh``.

Per dtype (float32, bfloat16): the four decoders side by side, interleaved (AR eager, AR with
transformers' static cache and compiled forward, Jacobi eager, Jacobi with ``compile=True``, which
captures CUDA graphs on CUDA) on the shipped SO-101 (21 tokens) and ALOHA (71 tokens) VLAs, whose
tokens are checked against AR; then the pass-cost curve (1..128 tokens per pass on a warm cache)
of a randomly initialised model with Llama-2-7B widths. Every record names its device and dtype.
``--device cpu`` with a small ``--seven-b-layers`` runs the same code on a CPU (the tests do).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from ..io import atomic_write_json, atomic_write_text
from ..machine import machine_info
from ..policies import checkpoint_path, display_path, load_vla
from .overhead import decoders, measure, vla_inputs
from .scaling import BLOCKS, _causal_lm_forward, llama_7b_shaped, pass_cost

__all__ = ["main"]

DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}


def vla_records(policies: Sequence[str], device: str, dtype: str, rounds: int) -> list[dict[str, Any]]:
    """The four decoders on each shipped policy, or a record of why a policy could not be loaded."""
    records = []
    for name in policies:
        try:
            policy = load_vla(checkpoint_path(name))[0]
        except (SystemExit, ImportError) as err:  # a LeRobot checkpoint without lerobot installed
            records.append({"policy": name, "device": device, "dtype": dtype, "skipped": str(err)})
            continue
        policy.model.to(device=device, dtype=DTYPES[dtype])
        n = policy.chunk_format.n_action_tokens + 1
        runs = measure(policy.model, vla_inputs(policy, device), n, decoders(n, True, device), rounds)
        records.append({"policy": name, "device": device, "dtype": dtype, "tokens_per_chunk": n, "runs": runs})
        del policy
    return records


def seven_b_curve(device: str, dtype: str, layers: int, blocks: Sequence[int], repeats: int) -> dict[str, Any]:
    """Seconds per pass of ``b`` tokens on a warm 280-token cache, Llama-2-7B widths, ``layers`` layers."""
    model = llama_7b_shaped(layers).to(device=device, dtype=DTYPES[dtype])
    prefix = torch.randint(32000, (1, 280), device=device)
    curve = pass_cost(_causal_lm_forward(model), prefix, 32000, blocks, repeats, torch.device(device))
    del model
    return {
        "device": device,
        "dtype": dtype,
        "layers": layers,
        "seconds": {str(b): s for b, s in curve.items()},
        "relative_to_one_token": {str(b): s / curve[1] for b, s in curve.items()},
    }


def markdown(report: dict[str, Any]) -> str:
    lines = [f"Device: {report['device_name']} ({report['device']}); total {report['wall_s']:.0f} s", ""]
    for record in report["vla"]:
        if "skipped" in record:
            lines.append(f"- {record['policy']} {record['dtype']}: skipped ({record['skipped']})")
            continue
        lines += [
            f"### {record['policy']} ({record['tokens_per_chunk']} tokens), {record['dtype']}",
            "",
            "| decoder | ms/chunk | passes | vs AR | vs AR compiled | tokens/s | first call s | same tokens |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for label, run in record["runs"].items():
            fast = "-" if run["vs_compiled_ar"] is None else f"{1 / run['vs_compiled_ar']:.2f}x"
            tps = record["tokens_per_chunk"] * 1000 / run["ms_per_chunk"]
            lines.append(
                f"| {label} | {run['ms_per_chunk']:.2f} | {run['passes']} | {1 / run['vs_ar']:.2f}x | {fast} | "
                f"{tps:.0f} | {run['first_call_s']:.1f} | {'yes' if run['same_tokens_as_ar'] else 'NO'} |"
            )
        lines.append("")
    for curve in report["pass_cost"]:
        cells = " | ".join(f"{b}: {r:.2f}x" for b, r in curve["relative_to_one_token"].items())
        lines.append(f"Pass cost, Llama-2-7B widths x {curve['layers']} layers, {curve['dtype']}: {cells}")
    return "\n".join(lines) + "\n"


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="pdvla bench gpu", description=__doc__)
    p.add_argument("--device", default="cuda")
    p.add_argument("--dtypes", default="float32,bfloat16")
    p.add_argument("--policies", default="so101_pdvla,aloha_pdvla", help="shipped checkpoints (pdvla checkpoints)")
    p.add_argument("--rounds", type=int, default=20)
    p.add_argument("--seven-b-layers", type=int, default=32, help="32: the whole Llama-2-7B depth")
    p.add_argument("--seven-b-dtype", default="bfloat16")
    p.add_argument("--blocks", default=",".join(map(str, BLOCKS)))
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/gpu.json"))
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit("--device cuda but torch sees no GPU; use --device cpu to try the script on a CPU")
    dtypes = [d for d in args.dtypes.split(",") if d]
    unknown = [d for d in [*dtypes, args.seven_b_dtype] if d not in DTYPES]
    if unknown:
        raise SystemExit(f"unknown dtype(s) {unknown}: use {sorted(DTYPES)}")
    start = time.perf_counter()
    policies = [p for p in args.policies.split(",") if p]
    vla = [record for dtype in dtypes for record in vla_records(policies, args.device, dtype, args.rounds)]
    blocks = [int(b) for b in args.blocks.split(",") if b]
    curve = seven_b_curve(args.device, args.seven_b_dtype, args.seven_b_layers, blocks, args.repeats)
    device_name = torch.cuda.get_device_name(0) if args.device.startswith("cuda") else "cpu"
    report = {
        "machine": machine_info(),
        "device": args.device,
        "device_name": device_name,
        "vla": vla,
        "pass_cost": [curve],
        "wall_s": time.perf_counter() - start,
        "out": display_path(args.out),
    }
    atomic_write_json(args.out, report)
    atomic_write_text(args.out.with_suffix(".md"), f"# `pdvla bench gpu`\n\n{markdown(report)}")
    print(markdown(report))
    return report
