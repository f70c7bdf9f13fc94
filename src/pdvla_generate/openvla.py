"""Jacobi decoding for OpenVLA-shaped models, whose forward refuses a multi-token window on a warm cache.

OpenVLA's ``OpenVLAForActionPrediction`` (trust_remote_code, pinned to transformers 4.40.1) runs
the prompt through its own forward, which inserts the image patch embeddings after BOS, and
afterwards accepts exactly one new token per cached step. A Jacobi window therefore cannot go
through ``model(...)``. This driver

* prefills through the model's own forward (so the image is encoded exactly as in greedy decoding),
* verifies each window on ``model.language_model`` (a plain causal LM) with position ids that
  continue from the cache length (patches + prompt), not from ``len(input_ids)``,
* rolls the cache back between passes (slicing the legacy tuple cache of 4.40, cropping later),

and runs the same fixed-point loop as every other path (``fixed_point.solve_blocks``). It does
not need ``custom_generate``, which 4.40 lacks; generation config, logits processors and
stopping criteria come from the release's own helpers (``compat.greedy_setup``).
"""

from __future__ import annotations

import time
from typing import Any

import torch

from .cache import cache_length, rollback
from .compat import forward_cache_key, greedy_setup, output_cache, supports_custom_generate
from .fixed_point import Output, emit_first
from .jacobi import JacobiOptions, check_generation_config, check_horizon, decode_blocks, finish
from .sampling import add_sampling_noise
from .stats import JacobiDecoderOnlyOutput, JacobiStats

__all__ = [
    "BLOCK_FORWARDS",
    "LanguageModelBlocks",
    "is_openvla_like",
    "language_model_generate",
    "prompt_mask",
    "select_block_forward",
    "window_positions",
]

BLOCK_FORWARDS = ("model", "language_model")
UNSUPPORTED = ("inputs_embeds", "streamer", "assistant_model", "negative_prompt_ids", "prefix_allowed_tokens_fn")


def is_openvla_like(model: Any) -> bool:
    """An image-prefix VLA that decodes through a ``language_model`` and exposes ``predict_action`` (OpenVLA)."""
    return callable(getattr(model, "predict_action", None)) and isinstance(
        getattr(model, "language_model", None), torch.nn.Module
    )


def select_block_forward(model: Any, block_forward: str | None) -> str:
    """Which forward verifies Jacobi windows: ``"model"`` (via generate's custom_generate) or ``"language_model"``."""
    if block_forward is None:
        block_forward = "language_model" if is_openvla_like(model) else "model"
    if block_forward not in BLOCK_FORWARDS:
        raise ValueError(f"unknown block_forward {block_forward!r}: use one of {BLOCK_FORWARDS} or None (detect)")
    if block_forward == "language_model" and not isinstance(getattr(model, "language_model", None), torch.nn.Module):
        raise ValueError(
            f"block_forward='language_model' needs a model with a `language_model` submodule (OpenVLA's shape); "
            f"{type(model).__name__} has none. Use block_forward='model'."
        )
    if block_forward == "model" and not supports_custom_generate():
        raise ValueError(
            "this transformers release has no custom_generate hook, which decoding='jacobi' needs for "
            f"{type(model).__name__}: upgrade to transformers >= 4.57. On older releases only OpenVLA-shaped "
            "models (a `language_model` submodule; enable(model, block_forward='language_model')) are supported."
        )
    return block_forward


def window_positions(sequence: torch.LongTensor, r: int, past: int) -> torch.LongTensor:
    """Position ids ``[1, r]`` of the last ``r`` tokens of ``sequence``: they follow the ``past`` cached positions.

    The cache also holds the image patches, so ``past`` exceeds the token count of ``sequence``; counting
    from ``sequence`` would place every window ``n_patches`` positions too early.
    """
    return torch.arange(past, past + r, device=sequence.device).unsqueeze(0)


class LanguageModelBlocks:
    """``model.language_model`` on the prefilled cache, as a :class:`~pdvla_generate.fixed_point.BlockModel`.

    Batch size 1 and no padding (what OpenVLA supports), so windows need no attention mask.
    """

    def __init__(self, language_model: torch.nn.Module, cache: Any) -> None:
        self.language_model = language_model
        self.cache = cache
        self.key = forward_cache_key(language_model)

    def run(self, sequence: torch.LongTensor, r: int, past: int) -> torch.Tensor:
        out = self.language_model(
            input_ids=sequence[:, -r:],
            position_ids=window_positions(sequence, r, past),
            use_cache=True,
            return_dict=True,
            **{self.key: self.cache},
        )
        cache = output_cache(out)  # 4.40: a new legacy tuple; later releases: the same Cache object
        self.cache = cache if cache is not None else self.cache
        return out.logits[:, -r:]

    def keep(self, past: int, fed: int, kept: int) -> None:
        self.cache = rollback(self.cache, past + fed, past + kept)


def prompt_mask(mask: torch.Tensor | None, input_ids: torch.LongTensor) -> torch.Tensor | None:
    """The prompt's attention mask, completed for the token ``predict_action`` appends.

    OpenVLA's ``predict_action`` adds token 29871 to ``input_ids`` without extending a given mask,
    so a processor-made mask is one position short; it gets a 1 for that token. The forward's
    cached steps take no mask at all, so a padded prompt cannot be decoded exactly: it is refused.
    """
    if mask is None:
        return None
    length = input_ids.shape[1]
    if mask.dim() != 2 or mask.shape[0] != input_ids.shape[0] or mask.shape[1] not in (length - 1, length):
        raise ValueError(
            f"attention_mask has shape {tuple(mask.shape)} for input_ids of shape {tuple(input_ids.shape)}: "
            "give a [1, prompt length] mask (or none)"
        )
    if not bool((mask == 1).all()):
        raise ValueError(
            "attention_mask has padding (zeros): this model's cached steps ignore the mask, so one unpadded "
            "prompt at a time is supported. Strip the padding, or pass no attention_mask."
        )
    if mask.shape[1] == length - 1:
        mask = torch.cat([mask, mask.new_ones(mask.shape[0], 1)], dim=-1)
    return mask


def _check_input_ids(args: tuple, kwargs: dict) -> torch.LongTensor:
    if len(args) > 1:
        raise TypeError("pass generate options by keyword: only input_ids may be positional with decoding='jacobi'")
    input_ids = args[0] if args else kwargs.pop("input_ids", None)
    for name in UNSUPPORTED:
        if kwargs.get(name) is not None:
            raise ValueError(f"{name} is not supported with decoding='jacobi' on this model; drop it")
    if not isinstance(input_ids, torch.Tensor) or input_ids.dim() != 2 or input_ids.dtype.is_floating_point:
        raise ValueError("decoding='jacobi' on this model needs input_ids, a LongTensor [1, prompt length]")
    if input_ids.shape[0] != 1:
        raise ValueError(
            f"batch size {input_ids.shape[0]}: this model (like OpenVLA's own generate) decodes one prompt at a "
            "time; call it once per prompt"
        )
    if input_ids.shape[1] == 0:
        raise ValueError("input_ids is empty: the prompt needs at least one token (BOS)")
    return input_ids


@torch.no_grad()
def language_model_generate(model: Any, *args: Any, **kwargs: Any) -> JacobiDecoderOnlyOutput | torch.LongTensor:
    """``model.generate(input_ids, ..., decoding="jacobi")`` for OpenVLA-shaped models; same result as greedy.

    Takes generate's keywords (``max_new_tokens``, ``pixel_values``, ``attention_mask``,
    ``do_sample=False``, ``return_dict_in_generate``, logits processors, ...) plus the Jacobi ones
    (``horizon``, ``init``, ``init_token_ids``, ``seed``, ``generator``; see ``jacobi_generate``).
    """
    start = time.perf_counter()
    kwargs = dict(kwargs)
    options = JacobiOptions.pop_from(kwargs)
    if options.compile:
        raise ValueError(
            "compile=True (the fixed-shape static-cache path) runs through transformers' generate and the model's "
            "own forward; OpenVLA's class decodes through its language_model instead, so it runs eager: drop compile"
        )
    input_ids = _check_input_ids(args, kwargs)
    config, processors, criteria, model_kwargs = greedy_setup(model, input_ids, kwargs)
    check_generation_config(config)
    processors = add_sampling_noise(processors, config, input_ids.shape[1], options.seed)
    if config.use_cache is False or model_kwargs.pop("use_cache", True) is False:
        raise ValueError("decoding='jacobi' needs a KV cache: call generate with use_cache=True (the default)")
    model._validate_model_kwargs(dict(model_kwargs))
    model_kwargs["attention_mask"] = prompt_mask(model_kwargs.get("attention_mask"), input_ids)

    out = Output.for_generate(input_ids, criteria, config)
    horizon = check_horizon(options.horizon, out.remaining)
    stats = JacobiStats(horizon=horizon)
    outputs = model(input_ids=input_ids, use_cache=True, return_dict=True, **model_kwargs)
    cache = output_cache(outputs)
    if cache is None:
        raise ValueError(f"{type(model).__name__}'s forward returned no KV cache; decoding='jacobi' needs one")
    past = cache_length(cache)
    emit_first(out, processors, outputs.logits[:, -1])
    vocab_size = outputs.logits.shape[-1]
    del outputs
    stats.prefill_time_s = time.perf_counter() - start

    blocks = LanguageModelBlocks(model.language_model, cache)
    decode_blocks(out, blocks, options, stats, vocab_size, config, processors, past, cache)
    return finish(model, out, blocks.cache, "past_key_values", stats, start, config)
