"""Every generative class transformers' auto mappings name, built tiny: greedy against Jacobi, or what went wrong.

    .venv/bin/python scripts/architecture_sweep.py [--only mamba,llama] [--out benchmarks/results]

Each class is built from its own configuration class with its sizes shrunk (a generic recipe; the hybrid and
state-space families whose layouts it cannot shrink get their own sizes in ``FAMILIES``; a class the recipe
still cannot build is reported as "build failed", which says nothing about Jacobi), prompted with random
text tokens, and decoded greedily and with ``decoding="jacobi"`` at horizons 1, 4 and the whole output.
Tokens and raw logits are compared. Outcomes: exact, fallback (one token per pass with a RuntimeWarning,
exact), refused (a ValueError from this package that names the reason), MISMATCH (a silent wrong answer:
the one outcome that is a bug of ours), crash (an exception inside this package), or the model's own
greedy generate failing on this tiny build (not ours). Writes ``architectures.{json,md}``. A developer tool
(minutes); the tests pin the families that matter in ``tests/test_architectures.py``.

``--rows`` sweeps per-row progress in a batch instead: three left-padded prompts, guesses equal to the
greedy answer but for one wrong cell at another position per row (so rows accept different amounts in a
pass and the cache gets holes), tokens compared (scores and logits would make the batch decode jointly),
into ``architectures_rows.{json,md}``; the detail says which classes decode row by row and why the others
decode jointly.

``--static`` sweeps the fixed-shape static-cache path of ``compile=True`` instead (run without compiling,
``compile={"disable": True}``: the shapes, positions, mask and cache rewinding are what can go wrong there,
not the compiler), into ``architectures_static.{json,md}``; "refused" then includes the families that
path turns away with their reason.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import traceback
import warnings
from pathlib import Path
from typing import Any

import torch
import transformers
from tqdm.auto import tqdm
from transformers.models.auto import modeling_auto

import pdvla_generate as pg
from pdvla_generate.io import atomic_write_json, atomic_write_text
from pdvla_generate.machine import machine_info, pin_threads

MAPPINGS = (
    "MODEL_FOR_CAUSAL_LM_MAPPING_NAMES",
    "MODEL_FOR_SEQ_TO_SEQ_CAUSAL_LM_MAPPING_NAMES",
    "MODEL_FOR_IMAGE_TEXT_TO_TEXT_MAPPING_NAMES",
)
SIZES = {
    "hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 2, "num_attention_heads": 2,
    "num_key_value_heads": 1, "head_dim": 16, "d_model": 32, "d_ff": 64, "d_kv": 16, "num_layers": 2,
    "num_decoder_layers": 2, "encoder_layers": 2, "decoder_layers": 2, "encoder_attention_heads": 2,
    "decoder_attention_heads": 2, "encoder_ffn_dim": 64, "decoder_ffn_dim": 64, "n_embd": 32, "n_layer": 2,
    "n_head": 2, "n_inner": 64, "num_local_experts": 2, "num_experts": 2, "num_experts_per_tok": 1,
    "moe_intermediate_size": 32, "shared_expert_intermediate_size": 32, "kv_lora_rank": 16, "q_lora_rank": 16,
    "qk_rope_head_dim": 8, "qk_nope_head_dim": 8, "v_head_dim": 16, "ffn_hidden_size": 64,
    "attention_hidden_size": 32, "rotary_dim": 8, "num_encoder_layers": 2,
    "index_topk": 4,  # sparse attention's top-k (DeepSeek V3.2, V4, A.X-K2): below the sequence, so it selects
}  # fmt: skip
_TEXT = dict(vocab_size=96, hidden_size=32, intermediate_size=64, num_attention_heads=2, num_key_value_heads=2,
             pad_token_id=0, bos_token_id=1, eos_token_id=2)  # fmt: skip
# a state-space layer beside an attention one, as layer_types names them (5.27 renamed "mamba" and "attention")
_RECORDS = hasattr(getattr(transformers.cache_utils, "LinearAttentionLayer", None), "activate_past_recording")
_HYBRID = ["linear_attention", "full_attention"] if _RECORDS else ["mamba", "attention"]
# Families the generic recipe cannot shrink (derived layer layouts, head widths that must add up), built from
# their configuration class with sizes that fit together, as transformers' own model testers size them.
FAMILIES = {
    "mamba2": dict(_TEXT, num_hidden_layers=2, state_size=8, num_heads=4, head_dim=16, n_groups=1, expand=2,
                   chunk_size=8),
    "jamba": dict(_TEXT, num_hidden_layers=2, attn_layer_period=2, attn_layer_offset=1, expert_layer_period=2,
                  expert_layer_offset=1, num_experts=2, mamba_d_state=8, use_mamba_kernels=False),
    "bamba": dict(_TEXT, num_hidden_layers=2, attn_layer_indices=[1], mamba_n_heads=4, mamba_d_head=16,
                  mamba_d_state=8, mamba_chunk_size=8),
    "granitemoehybrid": dict(_TEXT, num_hidden_layers=2, layer_types=_HYBRID,
                             mamba_n_heads=4, mamba_d_head=16, mamba_d_state=8, mamba_chunk_size=8),
    "zamba": dict(_TEXT, num_hidden_layers=6, attn_layer_period=2, attn_layer_offset=1, n_mamba_heads=2,
                  mamba_d_state=8, use_mamba_kernels=False),
    "zamba2": dict(_TEXT, num_hidden_layers=4, hybrid_layer_ids=[1, 3], n_mamba_heads=4, mamba_headdim=16,
                   layers_block_type=[_HYBRID[0], "hybrid"] * 2, mamba_d_state=8,
                   use_mamba_kernels=False),
    "kimi_linear": dict(_TEXT, num_hidden_layers=2, layer_types=["linear_attention", "full_attention"],
                        kv_lora_rank=16, qk_rope_head_dim=8, qk_nope_head_dim=8, v_head_dim=16, linear_head_dim=16,
                        linear_num_heads=2, num_experts=2, num_experts_per_token=1, moe_intermediate_size=16),
    "gemma4_text": dict(_TEXT, num_hidden_layers=2, num_key_value_heads=1, head_dim=16, sliding_window=16,
                        layer_types=["sliding_attention", "full_attention"], vocab_size_per_layer_input=96,
                        hidden_size_per_layer_input=8),
    "deepseek_v2": dict(_TEXT, num_hidden_layers=2, kv_lora_rank=16, q_lora_rank=16, qk_rope_head_dim=8,
                        qk_nope_head_dim=8, v_head_dim=16, n_routed_experts=4, num_experts_per_tok=2,
                        moe_intermediate_size=16, first_k_dense_replace=1, n_group=1, topk_group=1),
    "diffllama": dict(_TEXT, num_hidden_layers=2),
    "dory": dict(_TEXT, num_hidden_layers=3, n_input_layers=1, n_recurrent_layers=1, n_output_layers=1,
                 n_recurrent_loops=2, head_dim=16, sliding_window=8,
                 layer_types=["sliding_attention", "full_attention", "full_attention"]),
    "lfm2_moe": dict(_TEXT, num_hidden_layers=3, layer_types=["conv", "full_attention", "conv"], num_experts=2,
                     num_experts_per_tok=1, moe_intermediate_size=32, num_dense_layers=1),
    # transformers' own tester sizes: a sliding window of 8 and a top-k of 2 / 8, below the sequence, so the
    # compressed and sparse-selected attention of these families engages (a generic shrink leaves it idle)
    "deepseek_v4": dict(vocab_size=99, hidden_size=64, num_attention_heads=4, num_key_value_heads=1,
                        num_hidden_layers=2, num_experts_per_tok=2, moe_intermediate_size=64, head_dim=32,
                        max_position_embeddings=64, partial_rotary_factor=0.25, q_lora_rank=32, o_groups=2,
                        o_lora_rank=16, n_routed_experts=4, n_shared_experts=1, mlp_layer_types=["moe", "moe"],
                        layer_types=["heavily_compressed_attention", "compressed_sparse_attention"],
                        sliding_window=8, hc_mult=2, index_n_heads=2, index_head_dim=16, index_topk=2,
                        num_nextn_predict_layers=0, pad_token_id=0, bos_token_id=1, eos_token_id=2),
    "axk2": dict(vocab_size=99, hidden_size=32, intermediate_size=37, num_hidden_layers=2, num_attention_heads=4,
                 num_key_value_heads=4, n_routed_experts=8, num_experts_per_tok=2, kv_lora_rank=32,
                 q_lora_rank=16, qk_nope_head_dim=64, qk_rope_head_dim=64, v_head_dim=32, index_n_heads=2,
                 index_head_dim=64, index_topk=8, gated_norm_rank=4, mlp_layer_types=["dense", "sparse"],
                 moe_intermediate_size=16, pad_token_id=0, bos_token_id=1, eos_token_id=2),
    "recurrent_gemma": dict(_TEXT, num_hidden_layers=3, block_types=["recurrent", "recurrent", "attention"],
                            lru_width=32, attention_window_size=16, num_key_value_heads=1),
}  # fmt: skip
NEW_TOKENS = 8


def classes() -> list[tuple[str, str]]:
    """(model type, class name) of every generative head the auto mappings list, each once."""
    found: dict[str, str] = {}
    for mapping in MAPPINGS:
        for model_type, name in getattr(modeling_auto, mapping, {}).items():
            name = name if isinstance(name, str) else name[0]
            own = name.lower().startswith(model_type.replace("_", "").replace("-", ""))
            if name not in found or own:  # a class several types share (exaone -> Llama) under its own type
                found[name] = model_type
    return sorted((t, n) for n, t in found.items())


def shrink(config: Any) -> None:
    """Tiny sizes on the config and every sub-config (text_config, vision_config, ...)."""
    for key, value in SIZES.items():
        unset = key in ("head_dim", "num_key_value_heads") and key in vars(config) and vars(config)[key] is None
        if unset or isinstance(getattr(config, key, None), int) and not isinstance(getattr(config, key), bool):
            with contextlib.suppress(AttributeError, NotImplementedError):  # derived sizes (properties)
                setattr(config, key, value)
    rope_parameters = getattr(config, "rope_parameters", None)
    if "mrope_section" in getattr(config, "ignore_keys_at_rope_validation", ()) and isinstance(rope_parameters, dict):
        # multimodal rotary sections (Qwen2-VL, GLM-4V): they must add up to the shrunk rotary half-width
        head_dim = getattr(config, "head_dim", None) or config.hidden_size // config.num_attention_heads
        half = int(head_dim * rope_parameters.get("partial_rotary_factor", 1.0)) // 2
        rope_parameters["mrope_section"] = [half // 3, half // 3, half - 2 * (half // 3)]
    layer_types = getattr(config, "layer_types", None)
    if isinstance(layer_types, list) and layer_types and hasattr(config, "num_hidden_layers"):
        kinds = list(dict.fromkeys(layer_types))  # keep every kind (a hybrid needs its attention layers too)
        layers = max(config.num_hidden_layers, len(kinds))
        with contextlib.suppress(AttributeError):  # some configs derive layer_types from other fields
            config.num_hidden_layers = layers
            config.layer_types = (kinds * layers)[:layers]
    rope = getattr(config, "qk_rope_head_dim", None)
    if isinstance(getattr(config, "kv_lora_rank", None), int) and isinstance(rope, int):
        # multi-head latent attention (DeepSeek V2/V3 and kin): the rotary part sets head_dim, keys and values
        # are expanded per head, so the derived widths must follow the shrunk ones
        nope = getattr(config, "qk_nope_head_dim", 0)
        for key, value in (("head_dim", rope), ("num_key_value_heads", config.num_attention_heads),
                           ("qk_head_dim", rope + nope)):  # fmt: skip
            with contextlib.suppress(AttributeError):
                setattr(config, key, value)
    for value in list(vars(config).values()):
        if isinstance(value, transformers.PretrainedConfig):
            shrink(value)


def build(model_type: str, class_name: str, dtype: torch.dtype = torch.float32) -> Any:
    cls = getattr(transformers, class_name)
    config = transformers.AutoConfig.for_model(model_type)
    own = getattr(cls, "config_class", None)
    if isinstance(own, type) and not isinstance(config, own):  # e.g. a text-only head of a multimodal type
        config = own()
    if model_type in FAMILIES:
        config = type(config)(**FAMILIES[model_type])
    else:
        shrink(config)
    if dtype == torch.float64:
        config._experts_implementation = "eager"  # MoE classes: the grouped kernels take no float64
    torch.manual_seed(0)
    model = cls(config).eval()
    with torch.no_grad():
        for parameter in model.parameters():
            if parameter.dim() > 1:
                parameter.mul_(4.0)
    return pg.enable(model.to(dtype))


def vocab_size(model: Any) -> int:
    config = model.config
    text = getattr(config, "text_config", None) or getattr(config, "decoder", None) or config
    return int(getattr(text, "vocab_size", None) or getattr(config, "vocab_size", 1000))


class Timeout(Exception):
    pass


def _alarm(signum: int, frame: Any) -> None:
    raise Timeout


def jacobi_run(model: Any, kwargs: dict[str, Any], **options: Any) -> tuple[Any, dict[str, Any] | None]:
    """Jacobi's output, or the outcome that ends the check: refused (our ValueError) or crash."""
    try:
        return model.generate(**kwargs, decoding="jacobi", **options), None
    except Timeout:
        raise  # the sweep's own time limit, recorded as "timeout"
    except ValueError as err:
        if "pdvla" in "".join(traceback.format_tb(err.__traceback__)):
            return None, {"result": "refused", "detail": str(err)[:200]}
        return None, {"result": "crash", "detail": f"ValueError: {str(err)[:160]}"}
    except Exception as err:  # noqa: BLE001
        return None, {"result": "crash", "detail": f"{type(err).__name__}: {str(err)[:160]}"}


DRAWS = (0, 1)  # input draws per class: one draw let a wrong position pass where its tokens happened to agree


def check(model: Any, jacobi_options: dict[str, Any] | None = None) -> dict[str, Any]:
    """Greedy against Jacobi on each draw: random guesses at horizons 1, 4 and the whole output, then a warm start
    (greedy's answer, every third token wrong) whose passes commit several tokens; tokens and raw logits."""
    outcome: dict[str, Any] = {"result": "exact", "passes": {}}
    for draw in DRAWS:
        ids = torch.randint(10, min(vocab_size(model), 1000), (1, 6), generator=torch.Generator().manual_seed(draw))
        kwargs = dict(input_ids=ids, attention_mask=torch.ones_like(ids), max_new_tokens=NEW_TOKENS, do_sample=False,
                      min_new_tokens=NEW_TOKENS, return_dict_in_generate=True, output_logits=True)  # fmt: skip
        start = model.generation_config.decoder_start_token_id
        if getattr(model.config, "is_encoder_decoder", False) and start is None:
            kwargs["decoder_start_token_id"] = 0
        try:
            ar = model.generate(**kwargs)
        except Exception as err:  # noqa: BLE001 - the model's own greedy loop; not ours
            return {"result": "greedy fails", "detail": f"{type(err).__name__}: {str(err)[:160]}"}
        near = ar.sequences[:, -NEW_TOKENS:].clone()
        near[:, 2::3] = (near[:, 2::3] + 1) % min(vocab_size(model), 1000)
        runs = [(f"horizon {h}", {"horizon": h, "seed": 0}) for h in (1, 4, NEW_TOKENS)]
        runs.append(("warm start", {"horizon": NEW_TOKENS, "init": near}))
        for label, run in runs:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                jac, ended = jacobi_run(model, kwargs, **run, **(jacobi_options or {}))
                if ended is not None:
                    return ended
            gap = max(float((a - b).abs().max()) for a, b in zip(ar.logits, jac.logits, strict=True))
            scale = max(float(a.abs().max()) for a in ar.logits) or 1.0
            if not torch.equal(ar.sequences, jac.sequences) or gap > 1e-3 * scale + 1e-4:
                detail = f"draw {draw}, {label}: logits {gap:.2e} off on a {scale:.2e} scale"
                return {"result": "MISMATCH", "detail": detail}
            if draw == DRAWS[0] and "seed" in run:
                outcome["passes"][run["horizon"]] = jac.jacobi.forward_passes
            if any(w.category is RuntimeWarning and "one token per pass" in str(w.message) for w in caught):
                outcome["result"] = "fallback"
    return outcome


def check_rows(model: Any) -> dict[str, Any]:
    """Per-row progress on a left-padded batch of three, with guesses that make rows accept differently, and
    the holes squeezed out of the cache after every pass (compaction, which otherwise waits for a quarter)."""
    with _compaction_forced():
        return _check_rows(model)


@contextlib.contextmanager
def _compaction_forced() -> Any:
    from pdvla_generate import rows

    waste, rows.COMPACT_WASTE = rows.COMPACT_WASTE, 0.0
    try:
        yield
    finally:
        rows.COMPACT_WASTE = waste


def _check_rows(model: Any) -> dict[str, Any]:
    generator = torch.Generator().manual_seed(0)
    ids = torch.randint(10, min(vocab_size(model), 1000), (3, 7), generator=generator)
    mask = torch.ones_like(ids)
    mask[1, :2] = mask[2, :4] = 0
    kwargs = dict(input_ids=ids, attention_mask=mask, max_new_tokens=NEW_TOKENS, do_sample=False,
                  min_new_tokens=NEW_TOKENS, return_dict_in_generate=True)  # fmt: skip
    try:
        ar = model.generate(**kwargs)
    except Exception as err:  # noqa: BLE001 - the model's own greedy loop; not ours
        return {"result": "greedy fails", "detail": f"{type(err).__name__}: {str(err)[:160]}"}
    answer = ar.sequences[:, ids.shape[1] :]
    guesses = answer.clone()
    for row, cell in enumerate((2, 5, 3)):
        if cell < guesses.shape[1]:
            guesses[row, cell] = (guesses[row, cell] + 1) % min(vocab_size(model), 1000)
    outcome: dict[str, Any] = {"result": "exact", "passes": {}}
    for horizon in (1, 4, NEW_TOKENS):
        jac, ended = jacobi_run(model, kwargs, horizon=horizon, init=guesses)
        if ended is not None:
            return ended
        if not torch.equal(ar.sequences, jac.sequences):
            return {"result": "MISMATCH", "detail": f"horizon {horizon}, row by row: {jac.jacobi.per_row}"}
        outcome["passes"][horizon] = jac.jacobi.forward_passes
        if horizon == NEW_TOKENS:
            outcome["detail"] = "row by row" if jac.jacobi.per_row else f"jointly: {jac.jacobi.joint_reason}"
    return outcome


def markdown(records: list[dict[str, Any]]) -> str:
    counts: dict[str, int] = {}
    for r in records:
        counts[r["result"]] = counts.get(r["result"], 0) + 1
    summary = ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))
    head = "| model type | class | result | passes at h 1/4/8 (AR: 7) | detail |"
    lines = [f"transformers {transformers.__version__}: {summary}", "", head, "|---|---|---|---|---|"]
    for r in records:
        passes = "/".join(str(p) for p in r.get("passes", {}).values())
        detail = str(r.get("detail", "")).replace("|", "\\|").replace("\n", " ")
        lines.append(f"| {r['model_type']} | {r['class']} | {r['result']} | {passes} | {detail} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--only", default="", help="comma-separated model types")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    p.add_argument("--timeout", type=int, default=90, help="seconds per class")
    p.add_argument("--static", action="store_true", help="the fixed-shape static-cache path of compile=True")
    p.add_argument("--rows", action="store_true", help="per-row progress in a left-padded batch (tokens)")
    p.add_argument("--tag", default="", help="appended to the file names, e.g. the transformers release")
    p.add_argument("--float64", action="store_true", help="float64 (the MoE classes that refuse it: float32)")
    args = p.parse_args(argv)
    options = {"compile": {"disable": True}} if args.static else {}
    pin_threads()
    transformers.logging.set_verbosity_error()
    only = {t for t in args.only.split(",") if t}
    todo = [(t, n) for t, n in classes() if not only or t in only]
    records = []
    signal.signal(signal.SIGALRM, _alarm)
    for model_type, name in tqdm(todo, desc="classes"):
        record: dict[str, Any] = {"model_type": model_type, "class": name}
        signal.alarm(args.timeout)
        try:
            model = build(model_type, name, torch.float64 if args.float64 else torch.float32)
        except Timeout:
            record.update(result="build failed", detail="timeout")
        except Exception as err:  # noqa: BLE001 - the generic shrinking recipe does not fit every class
            record.update(result="build failed", detail=f"{type(err).__name__}: {str(err)[:120]}")
        else:
            try:
                record.update(check_rows(model) if args.rows else check(model, options))
                refused = any(word in str(record.get("detail", "")) for word in ("Double", "float64"))
                if args.float64 and record["result"] in ("greedy fails", "crash") and refused:
                    record.update(check(model.float(), options), detail="float32: this class refuses float64")
            except Timeout:
                record.update(result="timeout", detail=f"over {args.timeout} s")
        finally:
            signal.alarm(0)
        records.append(record)
    name = "architectures" + ("_static" if args.static else "_rows" if args.rows else "") + ("_subset" if only else "")
    name += "_float64" if args.float64 else ""
    name += f"_{args.tag}" if args.tag else ""
    atomic_write_json(args.out / f"{name}.json", {"machine": machine_info(), "runs": records})
    atomic_write_text(args.out / f"{name}.md", markdown(records))
    print(markdown(records))
    bad = [r for r in records if r["result"] in ("MISMATCH", "crash")]
    return bad


if __name__ == "__main__":
    sys.exit(1 if main() else 0)
