"""``model.generate(..., decoding="jacobi")`` on an unmodified transformers model.

``enable`` routes the ``decoding`` keyword: "autoregressive" (the default) calls the stock
generate untouched, "jacobi" calls it with ``custom_generate=jacobi_generate`` so that all of
generate's preparation (generation config, cache, multimodal encoding, logits processors,
stopping criteria) stays transformers' own. Models whose forward refuses a multi-token window on
a warm cache (OpenVLA) are decoded by ``openvla.language_model_generate`` instead, which verifies
windows on their ``language_model``; ``enable`` detects them or takes ``block_forward``.
"""

from __future__ import annotations

import functools
import types
from typing import Any

from transformers import GenerationMixin
from transformers.generation.stopping_criteria import StoppingCriteriaList

from .jacobi import JACOBI_KWARGS, jacobi_generate
from .openvla import language_model_generate, select_block_forward
from .stats import last_stats
from .support import UnsupportedModelError

__all__ = [
    "DECODINGS",
    "JacobiGenerationMixin",
    "RoutedGenerate",
    "enable",
    "disable",
    "generate",
    "install_enable_hint",
    "is_enabled",
    "last_stats",
]

DECODINGS = ("autoregressive", "jacobi")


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
    ran: list[bool] = []
    result = stock(*args, custom_generate=_tracked(ran), **_stop_strings_as_criteria(model, kwargs))
    if not ran:
        raise UnsupportedModelError(
            f"{type(model).__name__}.generate is its own decoding loop and ignored transformers' custom_generate "
            "hook, so decoding='jacobi' did not run (the result was its stock output). Use "
            "decoding='autoregressive'."
        )
    return result


def _tracked(ran: list[bool]) -> Any:
    """:func:`jacobi_generate` that notes it ran: a class whose own generate drops the hook must not pass
    its stock output off as Jacobi's (Dia, DiffusionGemma). ``wraps`` keeps the signature generate reads."""

    @functools.wraps(jacobi_generate)
    def run(*args: Any, **kwargs: Any) -> Any:
        ran.append(True)
        return jacobi_generate(*args, **kwargs)

    return run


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


class RoutedGenerate:
    """The ``generate`` that :func:`enable` puts on a model: a plain object, not a closure.

    It holds the model it belongs to as an attribute, so ``copy.deepcopy`` of the model maps it to
    the copy (the copy decodes with its own weights) and pickling / ``torch.save`` stores it with the
    model. ``previous`` is an instance-level ``generate`` the model had before (usually None: the class's).
    """

    def __init__(self, model: Any, route: str, previous: Any = None) -> None:
        self.model = model
        self.route = route
        self.previous = previous

    def stock(self) -> Any:
        """The model's own generate, bound to the model this object now belongs to."""
        return self.previous if self.previous is not None else types.MethodType(type(self.model).generate, self.model)

    def __call__(self, *args: Any, decoding: str = "autoregressive", **kwargs: Any) -> Any:
        return generate(
            self.model, *args, decoding=decoding, stock_generate=self.stock(), block_forward=self.route, **kwargs
        )

    def __repr__(self) -> str:
        return f"<pdvla_generate generate of {type(self.model).__name__} (block_forward={self.route!r})>"


def enable(model: Any, block_forward: str | None = None) -> Any:
    """Give ``model.generate`` a ``decoding`` keyword and return the same model.

    ``block_forward`` picks the forward that verifies Jacobi windows: "model" (the model's own, through
    generate's custom_generate hook), "language_model" (OpenVLA-shaped models, whose forward takes one
    token per cached step) or None: "language_model" for models with ``predict_action`` and a
    ``language_model`` submodule, else "model". The enabled model deep-copies, pickles and saves like
    a stock one (see :class:`RoutedGenerate`).
    """
    if not hasattr(model, "generate"):
        raise TypeError(f"{type(model).__name__} has no generate(); enable() expects a transformers generative model")
    route = select_block_forward(model, block_forward)
    disable(model)
    model.generate = RoutedGenerate(model, route, previous=vars(model).get("generate"))
    return model


def disable(model: Any) -> Any:
    """Undo :func:`enable` and return the same model."""
    routed = vars(model).get("generate") if hasattr(model, "__dict__") else None
    if isinstance(routed, RoutedGenerate):
        if routed.previous is None:
            del model.generate
        else:
            model.generate = routed.previous
    return model


def is_enabled(model: Any) -> bool:
    return hasattr(model, "__dict__") and isinstance(vars(model).get("generate"), RoutedGenerate)


def _with_enable_hint(validate: Any) -> Any:
    """Wrap generate's keyword check so that ``decoding=`` on a model never enabled says what to do.

    Only the error message changes: a stock model's generate rejects ``decoding`` with "model_kwargs are
    not used by the model", which does not mention :func:`enable`; an enabled model whose class has a
    generate of its own (Musicgen) rejects the ``custom_generate`` that :func:`enable` passed, which no
    keyword of the caller's can fix.
    """

    def checked(self: Any, model_kwargs: dict[str, Any]) -> Any:
        try:
            return validate(self, model_kwargs)
        except ValueError as err:
            hook = model_kwargs.get("custom_generate")
            if getattr(hook, "__wrapped__", hook) is jacobi_generate:  # enabled; the class's generate has no hook
                raise UnsupportedModelError(
                    f"{err}\n{type(self).__name__}.generate is its own and does not take transformers' "
                    "custom_generate hook, so decoding='jacobi' cannot run on it; use decoding='autoregressive'."
                ) from err
            ours = [k for k in ("decoding", *JACOBI_KWARGS) if k in model_kwargs]
            if not ours:
                raise
            raise ValueError(
                f"{err}\n{ours} are pdvla_generate keywords: call pdvla_generate.enable(model) once before "
                "generate, or pass custom_generate=pdvla_generate.jacobi_generate (without decoding=)."
            ) from err

    checked._pdvla_hint = True  # type: ignore[attr-defined]
    return checked


def install_enable_hint() -> None:
    """Install :func:`_with_enable_hint` on transformers' ``GenerationMixin`` once (idempotent)."""
    validate = getattr(GenerationMixin, "_validate_model_kwargs", None)
    if validate is not None and not getattr(validate, "_pdvla_hint", False):
        GenerationMixin._validate_model_kwargs = _with_enable_hint(validate)


class JacobiGenerationMixin:
    """Put before the transformers class in your own model: ``class MyVLA(JacobiGenerationMixin, LlamaForCausalLM)``."""

    def generate(self, *args: Any, decoding: str = "autoregressive", **kwargs: Any) -> Any:
        return generate(self, *args, decoding=decoding, stock_generate=super().generate, **kwargs)
