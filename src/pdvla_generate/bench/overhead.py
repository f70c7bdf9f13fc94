"""``pdvla bench overhead``: what one decoding pass costs beyond the forward itself.

Jacobi with ``horizon=1`` feeds exactly what AR feeds (one token on the same warm cache), so its
time per chunk against AR's is the host cost of the fixed-point loop: guesses, acceptance,
stopping criteria, cache roll-back. Both run the shipped VLA on the same prompt, interleaved, eager
and compiled (transformers' static cache + compiled forward for AR, ``compile=True`` for Jacobi).
The file imports only the package's public modules, so it also measures an older checkout:
``PYTHONPATH=<old checkout>/src python src/pdvla_generate/bench/overhead.py --eager-only --label before``.
"""

from __future__ import annotations

import argparse
import json
import statistics
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from pdvla_generate.io import atomic_write_json, atomic_write_text
from pdvla_generate.machine import machine_info, pin_threads, timed
from pdvla_generate.policies import checkpoint_path, display_path, load_vla

__all__ = ["decoders", "main", "measure"]


def decoders(n_tokens: int, compiled: bool, device: torch.device | str = "cpu") -> dict[str, dict[str, Any]]:
    """generate keywords per decoder: AR and Jacobi at horizon 1 and at the whole chunk, eager (and compiled)."""
    out: dict[str, dict[str, Any]] = {
        "AR": {},
        "Jacobi h=1": {"decoding": "jacobi", "horizon": 1},
        f"Jacobi h={n_tokens}": {"decoding": "jacobi", "horizon": n_tokens},
    }
    if compiled:
        from pdvla_generate.static import compiled_ar_kwargs

        out["AR compiled"] = compiled_ar_kwargs(torch.device(device))
        out["Jacobi h=1 compiled"] = {"decoding": "jacobi", "horizon": 1, "compile": True}
        out[f"Jacobi h={n_tokens} compiled"] = {"decoding": "jacobi", "horizon": n_tokens, "compile": True}
    return out


def measure(
    model: Any, inputs: dict[str, torch.Tensor], n_tokens: int, options: dict[str, dict[str, Any]], rounds: int
) -> dict[str, dict[str, Any]]:
    """Median ms per chunk and per pass of each decoder, interleaved over ``rounds``; tokens checked against AR."""
    common = {"max_new_tokens": n_tokens, "do_sample": False, "return_dict_in_generate": True}
    times: dict[str, list[float]] = {name: [] for name in options}
    passes: dict[str, int] = {}
    first: dict[str, float] = {}
    same: dict[str, bool] = {}
    reference = None
    device = inputs["input_ids"].device
    with torch.no_grad():
        for round_ in tqdm(range(rounds + 1), desc="overhead"):
            for name, kwargs in options.items():
                out, seconds = timed(lambda kwargs=kwargs: model.generate(**inputs, **common, **kwargs), device)
                if round_ == 0:
                    first[name] = seconds  # compilation included
                    stats = getattr(out, "jacobi", None)
                    new_tokens = out.sequences.shape[1] - inputs["input_ids"].shape[1]
                    passes[name] = stats.forward_passes if stats is not None else new_tokens - 1  # AR: all but the last
                    reference = out.sequences if reference is None else reference
                    same[name] = bool(torch.equal(out.sequences, reference))
                    continue
                times[name].append(seconds)
    ar_ms = 1000 * statistics.median(times["AR"])
    fast_ar = 1000 * statistics.median(times["AR compiled"]) if "AR compiled" in times else None
    report = {}
    for name, values in times.items():
        ms = 1000 * statistics.median(values)
        ref = fast_ar if "compiled" in name else ar_ms  # the AR of the same regime
        one_token = passes[name] == passes["AR"]  # Jacobi at horizon 1: the same forwards as AR
        report[name] = {
            "ms_per_chunk": ms,
            "passes": passes[name],
            "extra_ms_per_pass": (ms - ref) / passes[name] if one_token and ref and "Jacobi" in name else None,
            "vs_ar": ms / ar_ms,
            "vs_compiled_ar": ms / fast_ar if fast_ar else None,
            "first_call_s": first[name],
            "same_tokens_as_ar": same[name],
        }
    return report


def vla_inputs(policy: Any, device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
    """The prompt of one observation with blank camera images and a zero state (the prompt's length is real)."""
    cfg = policy.config
    images = [np.zeros((cfg.image_size, cfg.image_size, 3), dtype=np.uint8)] * cfg.num_images
    state = np.zeros((1, cfg.state_dim)) if getattr(cfg, "state_dim", 0) else None
    batch = policy.processor([images], ["pick up the cube"], state)
    dtype = next(policy.model.parameters()).dtype
    return {
        "input_ids": batch["input_ids"].to(device),
        "attention_mask": batch["attention_mask"].to(device),
        "pixel_values": batch["pixel_values"].to(device=device, dtype=dtype),
    }


def _cell(value: float | None, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def markdown(report: dict[str, Any]) -> str:
    rows = [
        f"| {label} | {run['ms_per_chunk']:.2f} | {run['passes']} | {_cell(run.get('extra_ms_per_pass'), '+.3f')} | "
        f"{run['vs_ar']:.2f}x | "
        f"{'-' if run['vs_compiled_ar'] is None else format(run['vs_compiled_ar'], '.2f') + 'x'} | "
        f"{run['first_call_s']:.1f} | {'yes' if run['same_tokens_as_ar'] else 'NO'} |"
        for label, run in report["runs"].items()
    ]
    head = (
        "| decoder | ms/chunk | passes | host ms per pass beyond AR's | time vs AR | time vs AR compiled | "
        "first call s | same tokens |\n"
        "|---|---|---|---|---|---|---|---|"
    )
    return f"{report['label']} ({report['model']}, machine: {report['machine']['device']})\n\n{head}\n" + "\n".join(
        rows
    )


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="pdvla bench overhead", description=__doc__)
    p.add_argument("--policy", type=Path, default=checkpoint_path("so101_pdvla"))
    p.add_argument("--rounds", type=int, default=40)
    p.add_argument("--eager-only", action="store_true", help="skip the compiled decoders (older releases lack them)")
    p.add_argument("--label", default="after", help="names this measurement in the file (e.g. before / after)")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/pass_overhead.json"))
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    policy = load_vla(args.policy)[0]
    n_tokens = policy.chunk_format.n_action_tokens + 1
    runs = measure(policy.model, vla_inputs(policy), n_tokens, decoders(n_tokens, not args.eager_only), args.rounds)
    report = {"label": args.label, "model": display_path(args.policy), "machine": machine_info(), "runs": runs}
    previous = json.loads(args.out.read_text()).get("measurements", []) if args.out.exists() else []
    kept = [m for m in previous if m.get("label") != args.label]
    atomic_write_json(args.out, {"measurements": [*kept, report]})
    text = "\n\n".join(markdown(m) for m in [*kept, report])
    atomic_write_text(args.out.with_suffix(".md"), f"# Host cost per pass (`pdvla bench overhead`)\n\n{text}\n")
    print(markdown(report))
    return report


if __name__ == "__main__":
    pin_threads()
    main()
