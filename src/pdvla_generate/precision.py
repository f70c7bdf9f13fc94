"""Logits in float32 from a bfloat16 model: fewer ties, so fewer chunks where Jacobi and AR part ways.

In bfloat16 the LM head rounds every logit to 8 significant bits, so two action bins often tie exactly.
AR's one-token pass and Jacobi's window compute the same logits through different matmul shapes; where
one rounds to a tie and the other does not, the argmax differs and the chunks part. Computing the head in
float32 (its input and weight upcast, products summed and kept in float32) removes the ties the rounding
makes; the differences left come from the bfloat16 layers below it. The switch is on the model, not on a
call, so that both decoders (transformers' AR and ours, eager and compiled) read the same head.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn
from torch.nn import functional as F

__all__ = ["Float32Linear", "float32_logits", "has_float32_logits"]


class Float32Linear(nn.Linear):
    """An ``nn.Linear`` whose output is float32 whatever its parameters' dtype.

    :func:`float32_logits` swaps the head's class to this one, so the parameters, their names in the
    state dict and any weight tying stay those of the original ``nn.Linear``. The weight is upcast on
    every call rather than kept as a float32 copy: no second copy to keep in step with training or
    ``model.to``, at the price of one cast of the head per pass (measured in ``pdvla bench precision``).
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        bias = None if self.bias is None else self.bias.float()
        return F.linear(x.float(), self.weight.float(), bias)


def _head(model: Any) -> nn.Linear:
    head = model.get_output_embeddings() if hasattr(model, "get_output_embeddings") else None
    if not isinstance(head, nn.Linear):
        raise ValueError(
            f"float32_logits needs the model's LM head as an nn.Linear (get_output_embeddings()); "
            f"{type(model).__name__} gives {type(head).__name__}. Cast that head yourself, or keep its logits."
        )
    return head


def float32_logits(model: Any, enabled: bool = True) -> Any:
    """Compute ``model``'s LM head in float32 (``enabled=False`` restores the plain head); returns the model.

    Idempotent. Only the head's class changes, so saving, loading and weight tying are untouched; a
    compiled forward recompiles once after a switch, as after any change of a module's code.
    """
    head = _head(model)
    if enabled and type(head) is nn.Linear:
        head.__class__ = Float32Linear
    elif not enabled and type(head) is Float32Linear:
        head.__class__ = nn.Linear
    elif type(head) not in (nn.Linear, Float32Linear):
        raise ValueError(f"float32_logits takes a plain nn.Linear head, not a {type(head).__name__}")
    return model


def has_float32_logits(model: Any) -> bool:
    """Whether :func:`float32_logits` is on for ``model``."""
    return type(_head(model)) is Float32Linear
