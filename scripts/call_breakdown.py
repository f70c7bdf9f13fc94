"""Where one policy call's time goes, per decoder: generate's set-up, the prefill, the decoding passes (issue 33).

Each decoder decodes the same replayed observations, interleaved, with the policy's prepared generation config
(what ``VLAPolicy`` does) and without it ("before": generate then re-derives its config every call, checking the
model config by building a fresh default one). One torch thread; run it pinned, on an otherwise idle core:

    OMP_NUM_THREADS=1 taskset -c 1 .venv-sim/bin/python scripts/call_breakdown.py
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

import torch

from pdvla_generate.bench.replay import replay_observations
from pdvla_generate.bench.tables import markdown_rows
from pdvla_generate.io import atomic_write_json, atomic_write_text
from pdvla_generate.machine import machine_info
from pdvla_generate.policies import checkpoint_path, display_path, load_vla

DECODERS = {
    "AR": {"decoding": "autoregressive"},
    "AR compiled": {"decoding": "autoregressive", "compile": True},
    "Jacobi": {"decoding": "jacobi"},
    "Jacobi compiled": {"decoding": "jacobi", "compile": True},
}
PARTS = ("prepare_time_s", "prefill_forward_s", "decode_time_s", "after_s", "total_time_s")
PASSED = ("max_new_tokens", "do_sample", "return_dict_in_generate", "cache_implementation", "compile_config")


def as_keywords(generate):
    """``generate`` called as before issue 33: the policy's settings as keywords, no generation config."""

    def call(*args, generation_config, **kwargs):
        settings = {name: getattr(generation_config, name) for name in PASSED}
        return generate(*args, **kwargs, **{k: v for k, v in settings.items() if v is not None})

    return call


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policy", type=Path, default=checkpoint_path("so101_pdvla_dagger"))
    p.add_argument("--dataset", type=Path, default=Path("data/so101_bench"))
    p.add_argument("--calls", type=int, default=20)
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/call_breakdown_so101.json"))
    args = p.parse_args()
    torch.set_num_threads(1)
    policy, state_keys, camera_keys = load_vla(args.policy)
    size = policy.config.chunk_size
    observations = replay_observations(args.dataset, size, state_keys, camera_keys, 4, 8, size)
    generate = policy.model.generate
    modes = {"before": as_keywords(generate), "after": generate}
    parts: dict[tuple[str, str], dict[str, list[float]]] = {}
    with torch.no_grad():
        for call in range(args.calls + 2):  # two untimed rounds: compilation, allocation
            obs = observations[call % len(observations)]
            state = None if obs.state is None else obs.state[None]
            for mode, call_generate in modes.items():
                policy.model.generate = call_generate
                for name, options in DECODERS.items():
                    _, stats = policy.predict_action_chunks([obs.images], [obs.instruction], state, seed=0, **options)
                    if call < 2:
                        continue
                    stats["prefill_forward_s"] = stats["prefill_time_s"] - stats["prepare_time_s"]
                    stats["after_s"] = stats["total_time_s"] - stats["prefill_time_s"] - stats["decode_time_s"]
                    record = parts.setdefault((mode, name), {part: [] for part in PARTS})
                    for part in PARTS:
                        record[part].append(stats[part])
    policy.model.generate = generate
    records = [
        {"mode": mode, "decoder": name, **{part: statistics.median(v) for part, v in values.items()}}
        for (mode, name), values in parts.items()
    ]
    report = {"benchmark": "call breakdown", "machine": machine_info(), "policy": display_path(args.policy),
              "calls": args.calls, "records": records}  # fmt: skip
    header = ("generation config", "decoder", "set-up ms", "prefill ms", "passes ms", "after ms", "total ms")
    table = markdown_rows(
        header,
        ([r["mode"], r["decoder"], *(f"{1000 * r[part]:.1f}" for part in PARTS)] for r in records),
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out, report)
    atomic_write_text(args.out.with_suffix(".md"), f"# Where a call's time goes: {report['policy']}\n\n{table}")
    print(table)
    print(f"medians of {args.calls} calls each; {display_path(args.out)}")


if __name__ == "__main__":
    main()
