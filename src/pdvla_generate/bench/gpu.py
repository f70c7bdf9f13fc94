"""``pdvla bench gpu``: the one-shot accelerator benchmark behind ``benchmarks/gpu.sh``.

Per dtype (float32, bfloat16): the four decoders side by side, interleaved (AR eager, AR with
transformers' static cache and compiled forward, Jacobi eager, Jacobi with ``compile=True``, which
captures CUDA graphs on CUDA) on the shipped SO-101 (21 tokens) and ALOHA (71 tokens) VLAs, whose
tokens are checked against AR; then the pass-cost curve (1..128 tokens per pass on a warm cache)
of a randomly initialised model with Llama-2-7B widths, at each of ``--curve-batches`` rows (does a pass of
``b`` tokens per row still cost what one token costs at batch 16 or 64?). ``--vla-batches`` runs the decoders
on batches of the observation's prompt too (Jacobi's compiled path row by row). Every record names its device
and dtype.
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


def vla_records(
    policies: Sequence[str], device: str, dtype: str, rounds: int, batches: Sequence[int] = (1,)
) -> list[dict[str, Any]]:
    """The four decoders on each shipped policy at each batch size, or a record of why a policy could not be
    loaded."""
    records = []
    for name in policies:
        try:
            policy = load_vla(checkpoint_path(name))[0]
        except (SystemExit, ImportError) as err:  # a LeRobot checkpoint without lerobot installed
            records.append({"policy": name, "device": device, "dtype": dtype, "skipped": str(err)})
            continue
        policy.model.to(device=device, dtype=DTYPES[dtype])
        n = policy.chunk_format.n_action_tokens + 1
        one = vla_inputs(policy, device)
        for batch in batches:
            inputs = {key: value.expand(batch, *value.shape[1:]).contiguous() for key, value in one.items()}
            runs = measure(policy.model, inputs, n, decoders(n, True, device), rounds)
            record = {"policy": name, "device": device, "dtype": dtype, "batch_size": batch, "tokens_per_chunk": n}
            records.append({**record, "runs": runs})
        del policy
    return records


def seven_b_curves(
    device: str, dtype: str, layers: int, blocks: Sequence[int], repeats: int, batches: Sequence[int] = (1,)
) -> list[dict[str, Any]]:
    """Seconds per pass of ``b`` tokens per row on a warm 280-token cache of each batch size, Llama-2-7B widths,
    ``layers`` layers."""
    model = llama_7b_shaped(layers).to(device=device, dtype=DTYPES[dtype])
    curves = []
    for batch in batches:
        prefix = torch.randint(32000, (batch, 280), device=device)
        curve = pass_cost(_causal_lm_forward(model), prefix, 32000, blocks, repeats, torch.device(device))
        curves.append(
            {
                "device": device,
                "dtype": dtype,
                "layers": layers,
                "batch_size": batch,
                "seconds": {str(b): s for b, s in curve.items()},
                "relative_to_one_token": {str(b): s / curve[1] for b, s in curve.items()},
            }
        )
    del model
    return curves


def markdown(report: dict[str, Any]) -> str:
    lines = [f"Device: {report['device_name']} ({report['device']}); total {report['wall_s']:.0f} s", ""]
    for record in report["vla"]:
        if "skipped" in record:
            lines.append(f"- {record['policy']} {record['dtype']}: skipped ({record['skipped']})")
            continue
        lines += [
            f"### {record['policy']} ({record['tokens_per_chunk']} tokens), {record['dtype']}, batch "
            f"{record.get('batch_size', 1)}",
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
        shape = f"Llama-2-7B widths x {curve['layers']} layers, {curve['dtype']}, batch {curve.get('batch_size', 1)}"
        lines.append(f"Pass cost, {shape}: {cells}")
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
    p.add_argument("--vla-batches", default="1,16", help="batch sizes for the VLA decoders (issue 33)")
    p.add_argument("--curve-batches", default="1,16,64", help="batch sizes for the 7B pass-cost curve")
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
    first, *more = [int(b) for b in args.vla_batches.split(",") if b] or [1]
    blocks = [int(b) for b in args.blocks.split(",") if b]
    curve_batches = [int(b) for b in args.curve_batches.split(",") if b]
    device_name = torch.cuda.get_device_name(0) if args.device.startswith("cuda") else "cpu"
    report: dict[str, Any] = {"machine": machine_info(), "device": args.device, "device_name": device_name}
    report.update(vla=[], pass_cost=[], out=display_path(args.out))

    def save() -> None:  # after every part: a run cut off by its time limit keeps what it measured
        report["wall_s"] = time.perf_counter() - start
        atomic_write_json(args.out, report)
        atomic_write_text(args.out.with_suffix(".md"), f"# `pdvla bench gpu`\n\n{markdown(report)}")

    for dtype in dtypes:
        report["vla"] += vla_records(policies, args.device, dtype, args.rounds, [first])
        save()
    layers, seven_b_dtype = args.seven_b_layers, args.seven_b_dtype
    for batch in curve_batches:
        report["pass_cost"] += seven_b_curves(args.device, seven_b_dtype, layers, blocks, args.repeats, [batch])
        save()
    for dtype in dtypes if more else ():  # the larger batches last: the least a cut-off run may lose
        report["vla"] += vla_records(policies, args.device, dtype, args.rounds, more)
        save()
    print(markdown(report))
    return report
