"""Model plumbing that differs between transformers releases.

The decoding loop asks for three things: run the prefill as ``generate`` would, build the inputs
of a k-token window on a warm cache, and advance the per-sequence keyword arguments (attention
mask, position ids, token type ids) by n committed tokens. 4.x slices inputs by
``cache_position`` and calls the cache ``past_key_values``; 5.x slices by
``next_sequence_length`` and, from 5.27 on, calls it ``cache``. This module hides that.

Drivers that cannot go through ``generate`` at all (4.40 has no ``custom_generate`` hook) get
generate's own preparation from :func:`greedy_setup`, built from helpers that kept their
signatures from 4.40 to 5.27.
"""

from __future__ import annotations

import inspect
from functools import cache
from typing import Any

import torch
from transformers import GenerationMixin
from transformers.generation.logits_process import LogitsProcessorList
from transformers.generation.stopping_criteria import StoppingCriteriaList

__all__ = [
    "CACHE_KEYS",
    "cache_key",
    "extend_kwargs",
    "forward_cache_key",
    "forward_takes",
    "multimodal_rope",
    "greedy_setup",
    "prefill",
    "supports_custom_generate",
    "window_inputs",
    "output_cache",
]

CACHE_KEYS = ("cache", "past_key_values")


@cache
def _generation_takes(name: str) -> bool:
    return name in inspect.signature(GenerationMixin.prepare_inputs_for_generation).parameters


@cache
def supports_custom_generate() -> bool:
    """Whether this release's generate has the ``custom_generate`` hook (4.57 on; 4.40 lacks it)."""
    return "custom_generate" in inspect.signature(GenerationMixin.generate).parameters


def forward_cache_key(module: Any) -> str:
    """The keyword ``module.forward`` takes its cache by: ``cache`` from 5.27 on, ``past_key_values`` before."""
    return "cache" if forward_takes(type(module), "cache") else "past_key_values"


def greedy_setup(
    model: Any, input_ids: torch.LongTensor, kwargs: dict
) -> tuple[Any, LogitsProcessorList, StoppingCriteriaList, dict]:
    """generate's preparation without generate: (generation config, logits processors, stopping criteria, model kwargs).

    The generation config merges the model's with ``kwargs`` and gets its lengths from the prompt
    (``max_new_tokens`` -> ``max_length``); processors and criteria are the ones generate builds
    for it, plus any passed in ``kwargs``. What is left of ``kwargs`` goes to the model.
    """
    kwargs = dict(kwargs)
    processors = LogitsProcessorList(kwargs.pop("logits_processor", None) or [])
    criteria = StoppingCriteriaList(kwargs.pop("stopping_criteria", None) or [])
    tokenizer = kwargs.pop("tokenizer", None)
    defaults = {"has_default_max_length": kwargs.get("max_length") is None}
    defaults["has_default_min_length"] = kwargs.get("min_length") is None
    config, model_kwargs = model._prepare_generation_config(kwargs.pop("generation_config", None), **kwargs)
    if hasattr(model, "_prepare_special_tokens"):
        model._prepare_special_tokens(config, "attention_mask" in model_kwargs, device=input_ids.device)
    length = input_ids.shape[1]
    model._prepare_generated_length(
        config, **defaults, model_input_name="input_ids", input_ids_length=length, inputs_tensor=input_ids
    )
    processors = _call_accepting(
        model._get_logits_processor,
        generation_config=config,
        input_ids_seq_length=length,
        encoder_input_ids=input_ids,
        prefix_allowed_tokens_fn=None,
        logits_processor=processors,
        device=input_ids.device,
        model_kwargs=model_kwargs,
    )
    if config.do_sample and hasattr(model, "_get_logits_warper"):  # < 4.42 builds the warpers apart
        warpers = _call_accepting(model._get_logits_warper, generation_config=config, device=input_ids.device)
        processors = LogitsProcessorList([*processors, *warpers])
    extra = {"tokenizer": tokenizer} if tokenizer is not None else {}
    criteria = _call_accepting(
        model._get_stopping_criteria, generation_config=config, stopping_criteria=criteria, **extra
    )
    return config, processors, criteria, model_kwargs


def _call_accepting(fn: Any, **kwargs: Any) -> Any:
    """Call ``fn`` with the keywords its signature on this release takes."""
    params = inspect.signature(fn).parameters
    return fn(**{k: v for k, v in kwargs.items() if k in params})


def cache_key(model_kwargs: dict) -> str:
    """The keyword this release's generate uses for the cache."""
    for key in CACHE_KEYS:
        if key in model_kwargs:
            return key
    return "cache" if _generation_takes("cache") else "past_key_values"


def output_cache(outputs: Any) -> Any:
    for key in CACHE_KEYS:
        value = outputs.get(key) if hasattr(outputs, "get") else getattr(outputs, key, None)
        if value is not None:
            return value
    return None


def extend_kwargs(model_kwargs: dict, n: int, encoder_decoder: bool = False) -> dict:
    """Per-token inputs extended by ``n`` positions, as ``n`` one-token generate steps would do.

    Attention mask: ones (an encoder-decoder's ``attention_mask`` is the encoder's and stays; its
    ``decoder_attention_mask`` grows); token type ids and Mllama's cross-attention mask: the last value
    repeated (PaliGemma's generated tokens, the image a generated token sees); multimodal token types:
    zeros (text); position ids: counting on from the last one.
    """
    if n == 0:
        return model_kwargs
    out = dict(model_kwargs)
    name = "decoder_attention_mask" if encoder_decoder else "attention_mask"
    if (mask := out.get(name)) is not None and mask.dim() == 2:
        out[name] = torch.cat([mask, mask.new_ones(mask.shape[0], n)], dim=-1)
    if (types := out.get("token_type_ids")) is not None:
        out["token_type_ids"] = torch.cat([types, types[:, -1:].expand(-1, n)], dim=-1)
    if (cross := out.get("cross_attention_mask")) is not None:  # Mllama's [batch, tokens, images, tiles]
        out["cross_attention_mask"] = torch.cat([cross, cross[:, -1:].expand(-1, n, *cross.shape[2:])], dim=1)
    if (mm := out.get("mm_token_type_ids")) is not None:
        out["mm_token_type_ids"] = torch.cat([mm, mm.new_zeros(mm.shape[0], n)], dim=-1)
    if (pos := out.get("position_ids")) is not None:
        step = torch.arange(1, n + 1, dtype=pos.dtype, device=pos.device).view(*([1] * (pos.dim() - 1)), n)
        out["position_ids"] = torch.cat([pos, pos[..., -1:] + step], dim=-1)
    return out


def prefill(model: Any, input_ids: torch.LongTensor, generation_config: Any, model_kwargs: dict) -> tuple[Any, dict]:
    """Run the prompt through the model exactly as the release's own greedy loop does."""
    if hasattr(model, "_prefill"):
        return model._prefill(input_ids, generation_config, model_kwargs), model_kwargs
    model_kwargs = model._get_initial_cache_position(input_ids.shape[1], input_ids.device, model_kwargs)
    model_inputs = model.prepare_inputs_for_generation(input_ids, **model_kwargs)
    return model(**model_inputs, return_dict=True), model_kwargs


def window_inputs(model: Any, sequence: torch.LongTensor, k: int, past: int, model_kwargs: dict) -> dict:
    """Inputs for the last ``k`` tokens of ``sequence`` on a cache that holds ``past`` positions.

    ``model_kwargs`` describe the committed ``past`` positions; they are extended here, not in place.
    """
    kwargs = extend_kwargs(model_kwargs, k, bool(getattr(model.config, "is_encoder_decoder", False)))
    kwargs.pop("inputs_embeds", None)
    extra: dict[str, Any] = {}
    if "cache_position" in kwargs:
        kwargs["cache_position"] = torch.arange(past, past + k, device=sequence.device)
    if _generation_takes("next_sequence_length"):
        extra = {"next_sequence_length": k, "is_first_iteration": False}
    model_inputs = model.prepare_inputs_for_generation(sequence, **extra, **kwargs)
    if k > 1 and not extra and getattr(model.config, "model_type", None) in PREFIX_LM_4X:
        model_inputs["attention_mask"] = causal_window_mask(kwargs.get("attention_mask"), past, k, model)
    if "logits_to_keep" in model_inputs or forward_takes(type(model), "logits_to_keep"):
        model_inputs["logits_to_keep"] = k
    return model_inputs


def multimodal_rope(model: Any) -> bool:
    """Whether the model computes its own multimodal rotary positions (``get_rope_index``, Qwen2-VL and kin)."""
    return any(hasattr(m, "get_rope_index") for m in (model, getattr(model, "model", None)) if m is not None)


# 4.x prefix-LM classes make the first ``k`` key columns of any multi-token forward visible to
# every query (meant for the prompt); a window longer than the prompt would see its own future.
PREFIX_LM_4X = ("paligemma",)


def causal_window_mask(mask2d: torch.Tensor | None, past: int, k: int, model: Any) -> torch.Tensor:
    """An inverted 4D mask [batch, 1, k, past + k]: window query i sees keys <= past + i that are not padding."""
    device = mask2d.device if mask2d is not None else model.device  # model.device is meta when offloaded
    dtype = getattr(getattr(model, "model", model), "text_config_dtype", None) or model.dtype  # the class's own
    keys = torch.arange(past + k, device=device)
    visible = (keys[None, :] <= (past + torch.arange(k, device=device))[:, None])[None, None]
    if mask2d is not None:
        visible = visible & mask2d[:, None, None, : past + k].to(device=device, dtype=torch.bool)
    fill = max(torch.finfo(dtype).min, torch.finfo(torch.float32).min)  # what 4.x masks use, even in float64
    return torch.zeros(visible.shape, dtype=dtype, device=device).masked_fill(~visible, fill)


@cache
def forward_takes(cls: type, name: str) -> bool:
    """Whether ``cls.forward`` takes the keyword ``name`` (cached per class)."""
    return name in inspect.signature(cls.forward).parameters
