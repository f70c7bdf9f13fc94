"""``model.generate(..., decoding="jacobi")`` on an unmodified transformers model.

``enable`` routes the ``decoding`` keyword: "autoregressive" (the default) calls the stock
generate untouched, "jacobi" calls it with ``custom_generate=jacobi_generate`` so that all of
generate's preparation (generation config, cache, multimodal encoding, logits processors,
stopping criteria) stays transformers' own. Models whose forward refuses a multi-token window on
a warm cache (OpenVLA) are decoded by ``openvla.language_model_generate`` instead, which verifies
windows on their ``language_model``; ``enable`` detects them or takes ``block_forward``.
"""

from __future__ import annotations

import types
from typing import Any

from transformers import GenerationMixin
from transformers.generation.stopping_criteria import StoppingCriteriaList

from .jacobi import JACOBI_KWARGS, jacobi_generate
from .openvla import language_model_generate, select_block_forward
from .stats import last_stats

__all__ = ["DECODINGS", "JacobiGenerationMixin", "enable", "disable", "generate", "is_enabled", "last_stats"]

DECODINGS = ("autoregressive", "jacobi")
_ORIGINAL = "_pdvla_original_generate"


def generate(
    model: Any,
    *args: Any,
    decoding: str = "autoregressive",
    stock_generate: Any = None,
    block_forward: str = "model",
    **kwargs: Any,
) -> Any:
    """Dispatch one generate call on ``decoding``; ``stock_generate`` is the generate to call (bound or not).

    ``block_forward``: "model" verifies Jacobi windows through the model's forward inside its generate
    (custom_generate), "language_model" through ``model.language_model`` (OpenVLA's shape).
    """
    stock = stock_generate if stock_generate is not None else types.MethodType(GenerationMixin.generate, model)
    if decoding == "autoregressive":
        misplaced = [k for k in JACOBI_KWARGS if k in kwargs]
        if misplaced:
            raise ValueError(f"{misplaced} only apply to decoding='jacobi'; drop them or pass decoding='jacobi'")
        return stock(*args, **kwargs)
    if decoding != "jacobi":
        raise ValueError(f"unknown decoding {decoding!r}: use one of {DECODINGS}")
    for name in ("assistant_model", "prompt_lookup_num_tokens"):
        if kwargs.get(name) is not None:
            raise ValueError(
                f"{name} selects assisted / prompt-lookup decoding, which cannot be combined with "
                "decoding='jacobi'; drop it or use decoding='autoregressive'."
            )
    if kwargs.get("custom_generate") is not None:
        raise ValueError("decoding='jacobi' sets custom_generate itself; do not pass both")
    if select_block_forward(model, block_forward) == "language_model":
        return language_model_generate(model, *args, **_stop_strings_as_criteria(model, kwargs))
    return stock(*args, custom_generate=jacobi_generate, **_stop_strings_as_criteria(model, kwargs))


def _stop_strings_as_criteria(model: Any, kwargs: dict) -> dict:
    """Build the stop-string criterion here: generate drops ``tokenizer`` on the custom_generate route."""
    tokenizer = kwargs.pop("tokenizer", None)
    config = kwargs.get("generation_config") or getattr(model, "generation_config", None)
    stop_strings = kwargs.pop("stop_strings", None) or getattr(config, "stop_strings", None)
    if not stop_strings:
        return kwargs
    if tokenizer is None:
        raise ValueError("stop_strings need the model's tokenizer: pass tokenizer=... to generate")
    from transformers.generation.stopping_criteria import StopStringCriteria  # absent before 4.41

    criteria = StoppingCriteriaList(kwargs.pop("stopping_criteria", None) or [])
    criteria.append(StopStringCriteria(tokenizer=tokenizer, stop_strings=stop_strings))
    if config is not None and getattr(config, "stop_strings", None):
        kwargs["stop_strings"] = None
    return {**kwargs, "stopping_criteria": criteria}


def enable(model: Any, block_forward: str | None = None) -> Any:
    """Give ``model.generate`` a ``decoding`` keyword and return the same model.

    ``block_forward`` picks the forward that verifies Jacobi windows: "model" (the model's own, through
    generate's custom_generate hook), "language_model" (OpenVLA-shaped models, whose forward takes one
    token per cached step) or None: "language_model" for models with ``predict_action`` and a
    ``language_model`` submodule, else "model".
    """
    if not hasattr(model, "generate"):
        raise TypeError(f"{type(model).__name__} has no generate(); enable() expects a transformers generative model")
    route = select_block_forward(model, block_forward)
    if is_enabled(model):
        disable(model)
    original = model.generate

    def routed(*args: Any, decoding: str = "autoregressive", **kwargs: Any) -> Any:
        return generate(model, *args, decoding=decoding, stock_generate=original, block_forward=route, **kwargs)

    routed.__doc__ = f"{original.__doc__ or ''}\n\ndecoding: 'autoregressive' (stock) or 'jacobi' (pdvla_generate)."
    setattr(model, _ORIGINAL, original)
    model.generate = routed
    return model


def disable(model: Any) -> Any:
    """Undo :func:`enable` and return the same model."""
    if is_enabled(model):
        original = getattr(model, _ORIGINAL)
        delattr(model, _ORIGINAL)
        if getattr(original, "__self__", None) is model and "generate" in vars(model):
            del model.generate
        else:
            model.generate = original
    return model


def is_enabled(model: Any) -> bool:
    return hasattr(model, _ORIGINAL)


class JacobiGenerationMixin:
    """Put before the transformers class in your own model: ``class MyVLA(JacobiGenerationMixin, LlamaForCausalLM)``."""

    def generate(self, *args: Any, decoding: str = "autoregressive", **kwargs: Any) -> Any:
        return generate(self, *args, decoding=decoding, stock_generate=super().generate, **kwargs)
