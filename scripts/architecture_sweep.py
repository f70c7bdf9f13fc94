"""Every generative class transformers' auto mappings name, built tiny: greedy against Jacobi, or what went wrong.

    .venv/bin/python scripts/architecture_sweep.py [--only mamba,llama] [--out benchmarks/results]

Each class is built from its own configuration class with its sizes shrunk (a generic recipe: a class the
recipe cannot shrink is reported as "build failed", which says nothing about Jacobi), prompted with random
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
from pdvla_generate.bench.machine import machine_info, pin_threads
from pdvla_generate.io import atomic_write_json, atomic_write_text

MAPPINGS = (
    "MODEL_FOR_CAUSAL_LM_MAPPING_NAMES",
    "MODEL_FOR_SEQ_TO_SEQ_CAUSAL_LM_MAPPING_NAMES",
    "MODEL_FOR_IMAGE_TEXT_TO_TEXT_MAPPING_NAMES",
)
SIZES = {
    "hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 2, "num_attention_heads": 2,
    "num_key_value_heads": 1, "head_dim": 16, "d_model": 32, "d_ff": 64, "d_kv": 16, "num_layers": 2,
    "num_decoder_layers": 2, "encoder_layers": 1, "decoder_layers": 2, "encoder_attention_heads": 2,
    "decoder_attention_heads": 2, "encoder_ffn_dim": 64, "decoder_ffn_dim": 64, "n_embd": 32, "n_layer": 2,
    "n_head": 2, "n_inner": 64, "num_local_experts": 2, "num_experts": 2, "num_experts_per_tok": 1,
    "moe_intermediate_size": 32, "shared_expert_intermediate_size": 32, "kv_lora_rank": 16, "q_lora_rank": 16,
    "qk_rope_head_dim": 8, "qk_nope_head_dim": 8, "v_head_dim": 16, "ffn_hidden_size": 64,
    "attention_hidden_size": 32,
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
        if isinstance(getattr(config, key, None), int) and not isinstance(getattr(config, key), bool):
            setattr(config, key, value)
    layer_types = getattr(config, "layer_types", None)
    if isinstance(layer_types, list) and layer_types and hasattr(config, "num_hidden_layers"):
        kinds = list(dict.fromkeys(layer_types))  # keep every kind (a hybrid needs its attention layers too)
        layers = max(config.num_hidden_layers, len(kinds))
        with contextlib.suppress(AttributeError):  # some configs derive layer_types from other fields
            config.num_hidden_layers = layers
            config.layer_types = (kinds * layers)[:layers]
    for value in list(vars(config).values()):
        if isinstance(value, transformers.PretrainedConfig):
            shrink(value)


def build(model_type: str, class_name: str) -> Any:
    cls = getattr(transformers, class_name)
    config = transformers.AutoConfig.for_model(model_type)
    own = getattr(cls, "config_class", None)
    if isinstance(own, type) and not isinstance(config, own):  # e.g. a text-only head of a multimodal type
        config = own()
    shrink(config)
    torch.manual_seed(0)
    model = cls(config).eval()
    with torch.no_grad():
        for parameter in model.parameters():
            if parameter.dim() > 1:
                parameter.mul_(4.0)
    return pg.enable(model)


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


def check(model: Any, jacobi_options: dict[str, Any] | None = None) -> dict[str, Any]:
    ids = torch.randint(10, min(vocab_size(model), 1000), (1, 6), generator=torch.Generator().manual_seed(0))
    kwargs = dict(input_ids=ids, attention_mask=torch.ones_like(ids), max_new_tokens=NEW_TOKENS, do_sample=False,
                  min_new_tokens=NEW_TOKENS, return_dict_in_generate=True, output_logits=True)  # fmt: skip
    if getattr(model.config, "is_encoder_decoder", False) and model.generation_config.decoder_start_token_id is None:
        kwargs["decoder_start_token_id"] = 0
    try:
        ar = model.generate(**kwargs)
    except Exception as err:  # noqa: BLE001 - the model's own greedy loop; not ours
        return {"result": "greedy fails", "detail": f"{type(err).__name__}: {str(err)[:160]}"}
    outcome: dict[str, Any] = {"result": "exact", "passes": {}}
    for horizon in (1, 4, NEW_TOKENS):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            jac, ended = jacobi_run(model, kwargs, horizon=horizon, seed=0, **(jacobi_options or {}))
            if ended is not None:
                return ended
        gap = max(float((a - b).abs().max()) for a, b in zip(ar.logits, jac.logits, strict=True))
        scale = max(float(a.abs().max()) for a in ar.logits) or 1.0
        if not torch.equal(ar.sequences, jac.sequences) or gap > 1e-3 * scale + 1e-4:
            return {"result": "MISMATCH", "detail": f"horizon {horizon}: logits {gap:.2e} off on a {scale:.2e} scale"}
        outcome["passes"][horizon] = jac.jacobi.forward_passes
        if any(w.category is RuntimeWarning and "one token per pass" in str(w.message) for w in caught):
            outcome["result"] = "fallback"
    return outcome


def check_rows(model: Any) -> dict[str, Any]:
    """Per-row progress on a left-padded batch of three, with guesses that make rows accept differently."""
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
            model = build(model_type, name)
        except Timeout:
            record.update(result="build failed", detail="timeout")
        except Exception as err:  # noqa: BLE001 - the generic shrinking recipe does not fit every class
            record.update(result="build failed", detail=f"{type(err).__name__}: {str(err)[:120]}")
        else:
            try:
                record.update(check_rows(model) if args.rows else check(model, options))
            except Timeout:
                record.update(result="timeout", detail=f"over {args.timeout} s")
        finally:
            signal.alarm(0)
        records.append(record)
    name = "architectures" + ("_static" if args.static else "_rows" if args.rows else "") + ("_subset" if only else "")
    name += f"_{args.tag}" if args.tag else ""
    atomic_write_json(args.out / f"{name}.json", {"machine": machine_info(), "runs": records})
    atomic_write_text(args.out / f"{name}.md", markdown(records))
    print(markdown(records))
    bad = [r for r in records if r["result"] in ("MISMATCH", "crash")]
    return bad


if __name__ == "__main__":
    sys.exit(1 if main() else 0)
