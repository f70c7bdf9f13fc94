"""The decoders a user could pick instead of (or as) PD-VLA, each one small class behind one call.

Every decoder runs through the same ``model.generate``; a decoder only says which keyword
arguments select it (``kwargs(context)``), so the benchmark loop, its timing and its checks exist
once. ``context`` carries what a decoder may use besides the prompt: the action token ids and,
for a warm start, the tokens of the policy's previous chunk.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import torch

from ..static import compiled_ar_kwargs

__all__ = ["Context", "Decoder", "Greedy", "Jacobi", "PromptLookup", "Assisted", "JACOBI_INITS"]

JACOBI_INITS = ("random", "pad", "repeat", "warm_start", "warm_start_extrapolate", "head", "head_warm_start")


@dataclass
class Context:
    """Per-observation inputs beside the prompt."""

    action_token_ids: torch.LongTensor
    warm_starts: dict[str, torch.LongTensor] = field(default_factory=dict)  # init name -> guesses [1, m*D+1]
    guess_head: Any = None  # the policy's guess_head.GuessHead, for init="head"
    seed: int = 0
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))


class Decoder(Protocol):
    method: str
    horizon: int | None
    init: str

    @property
    def label(self) -> str: ...

    def kwargs(self, context: Context) -> dict[str, Any]: ...

    def draft_model(self) -> Any: ...


@dataclass(frozen=True)
class Greedy:
    """transformers' own greedy loop: one token per forward pass (the reference).

    ``compiled``: transformers' own fast recipe, a static cache and a compiled forward
    (``static.compiled_ar_kwargs``), the strongest AR it offers.
    """

    compiled: bool = False
    method: str = field(default="autoregressive", init=False)
    horizon: int | None = field(default=None, init=False)
    init: str = field(default="-", init=False)

    @property
    def label(self) -> str:
        return "AR compiled" if self.compiled else "AR"

    def kwargs(self, context: Context) -> dict[str, Any]:
        return compiled_ar_kwargs(context.device) if self.compiled else {}

    def draft_model(self) -> Any:
        return None


@dataclass(frozen=True)
class Jacobi:
    """PD-VLA: blocks of ``horizon`` tokens solved by fixed-point iteration from the initial guess ``init``.

    ``warm_start`` guesses the previous chunk shifted by the executed steps (``warm_start_extrapolate``:
    the new steps continue its motion); where there is no previous chunk (an episode's first call)
    it falls back to random action tokens, as the policy does. ``head`` guesses with the policy's guess
    head (``head_warm_start``: the previous chunk's unexecuted steps first, the head after). ``refine``
    (a ``guesses.Refiner``, named ``refine_name``) rewrites the open guesses between passes.
    """

    horizon: int
    init: str = "random"
    refine: Any = field(default=None, compare=False, repr=False)
    refine_name: str = "-"
    compiled: bool = False
    method: str = field(default="jacobi", init=False)

    def __post_init__(self) -> None:
        if self.init not in JACOBI_INITS:
            raise ValueError(f"unknown Jacobi init {self.init!r}: use one of {JACOBI_INITS}")
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")

    @property
    def label(self) -> str:
        refine = "" if self.refine is None else f" + {self.refine_name}"
        compiled = " compiled" if self.compiled else ""
        return f"Jacobi n={self.horizon} {self.init}{refine}{compiled}"

    def kwargs(self, context: Context) -> dict[str, Any]:
        init: Any = self.init
        if self.init.startswith("head"):
            if context.guess_head is None:
                raise SystemExit(f"init={self.init!r} needs a guess head beside the policy: run pdvla sim train-guess")
            tail = context.warm_starts.get(self.init)
            init = context.guess_head if tail is None else context.guess_head.with_warm_start(tail, tail.shape[1])
        elif self.init.startswith("warm_start"):
            init = context.warm_starts.get(self.init, "random")
        options = {
            "decoding": "jacobi",
            "horizon": self.horizon,
            "init": init,
            "init_token_ids": context.action_token_ids,
            "seed": context.seed,
            "compile": self.compiled,
        }
        return options if self.refine is None else {**options, "refine": self.refine}

    def draft_model(self) -> Any:
        return None


@dataclass(frozen=True)
class PromptLookup:
    """transformers' prompt-lookup decoding: drafts copied from earlier n-grams of the sequence."""

    num_tokens: int = 10
    max_ngram: int = 2
    method: str = field(default="prompt_lookup", init=False)
    horizon: int | None = field(default=None, init=False)
    init: str = field(default="-", init=False)

    @property
    def label(self) -> str:
        return f"prompt lookup k={self.num_tokens} ngram<={self.max_ngram}"

    def kwargs(self, context: Context) -> dict[str, Any]:
        return {"prompt_lookup_num_tokens": self.num_tokens, "max_matching_ngram_size": self.max_ngram}

    def draft_model(self) -> Any:
        return None


@dataclass(frozen=True)
class Assisted:
    """transformers' assisted generation: a smaller draft model proposes, the target verifies."""

    draft: Any = field(compare=False, repr=False)
    name: str = "draft"
    method: str = field(default="assisted", init=False)
    horizon: int | None = field(default=None, init=False)
    init: str = field(default="-", init=False)

    @property
    def label(self) -> str:
        return f"assisted ({self.name})"

    def kwargs(self, context: Context) -> dict[str, Any]:
        return {"assistant_model": self.draft}

    def draft_model(self) -> Any:
        return self.draft
