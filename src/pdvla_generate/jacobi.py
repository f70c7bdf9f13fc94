"""Exact Jacobi (PD-VLA) decoding behind transformers' ``custom_generate`` hook.

Greedy decoding solves ``y_i = argmax p(y | y_<i, x)`` one token per forward pass. Jacobi
iteration guesses a whole block, runs one causal forward over it, and replaces every guess by
the model's argmax at its position. A token whose prefix is all correct is itself correct, so
each pass commits at least one token and the fixed point is the greedy output, reached in at
most n passes for a block of n (Gauss-Seidel across blocks when the horizon is shorter than
the output). Only the unconverged part of the block is fed again; the cache keeps the committed
prefix and forgets the rest.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Sequence
from typing import Any

import torch
from transformers.generation.logits_process import LogitsProcessorList
from transformers.generation.stopping_criteria import StoppingCriteriaList

from .cache import cache_length, prepare_for_rollback, rollback
from .compat import cache_key, extend_kwargs, output_cache, prefill, window_inputs
from .guesses import InitSpec, make_initial_guess
from .stats import JacobiDecoderOnlyOutput, JacobiStats, count_fixed

__all__ = ["jacobi_generate", "accepted_length", "check_horizon", "check_generation_config"]


def accepted_length(guesses: torch.LongTensor, outputs: torch.LongTensor) -> torch.LongTensor:
    """Tokens committed by one pass, per row.

    ``guesses[:, i]`` was fed at window position i + 1 and ``outputs[:, i]`` is the model's token
    for that position given the window before it. The first output is always right (its prefix is
    committed); each further one is right while every earlier guess matched.
    """
    matches = (guesses == outputs).long()
    return 1 + matches.cumprod(dim=-1).sum(dim=-1)


def check_horizon(horizon: Any, max_new_tokens: int) -> int:
    if horizon is None:
        return max(1, max_new_tokens)
    if isinstance(horizon, bool) or not isinstance(horizon, int):
        raise ValueError(f"horizon must be a positive integer (the Jacobi block size), got {horizon!r}")
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1 (the Jacobi block size), got {horizon}; use 1 for plain AR steps")
    return horizon


def check_generation_config(generation_config: Any) -> None:
    """Reject settings that Jacobi decoding cannot reproduce exactly."""
    if getattr(generation_config, "num_beams", 1) not in (None, 1):
        raise ValueError(
            f"decoding='jacobi' reproduces greedy search; num_beams={generation_config.num_beams} is beam search. "
            "Set num_beams=1 or use decoding='autoregressive'."
        )
    if getattr(generation_config, "do_sample", False):
        raise ValueError(
            "decoding='jacobi' is greedy: do_sample=True is not supported yet. Pass do_sample=False "
            "or use decoding='autoregressive' for sampling."
        )
    if getattr(generation_config, "prompt_lookup_num_tokens", None) is not None:
        raise ValueError(
            "prompt lookup decoding and decoding='jacobi' are two different decoders; drop "
            "prompt_lookup_num_tokens or use decoding='autoregressive'."
        )
    if getattr(generation_config, "num_return_sequences", 1) not in (None, 1):
        raise ValueError("greedy decoding returns one sequence per prompt: set num_return_sequences=1")


class _Output:
    """The growing output: appends tokens one at a time and applies the stopping criteria like AR does."""

    def __init__(
        self, input_ids: torch.LongTensor, stopping_criteria: StoppingCriteriaList, generation_config: Any
    ) -> None:
        self.ids = input_ids
        self.prompt_length = input_ids.shape[1]
        self.stopping_criteria = stopping_criteria
        self.max_length = int(generation_config.max_length)
        self.pad = generation_config._pad_token_tensor
        self.has_eos = any(hasattr(c, "eos_token_id") for c in stopping_criteria)
        want = bool(generation_config.return_dict_in_generate)
        self.scores: tuple | None = () if want and generation_config.output_scores else None
        self.logits: tuple | None = () if want and generation_config.output_logits else None
        self.unfinished = torch.ones(input_ids.shape[0], dtype=torch.bool, device=input_ids.device)

    @property
    def remaining(self) -> int:
        return self.max_length - self.ids.shape[1]

    def mask_finished(self, tokens: torch.LongTensor) -> torch.LongTensor:
        """Finished rows emit padding, as in transformers' greedy loop."""
        if not self.has_eos or self.pad is None:
            return tokens
        keep = self.unfinished.view(-1, *([1] * (tokens.dim() - 1)))
        return torch.where(keep, tokens, self.pad.to(tokens.device))

    def emit(self, tokens: torch.LongTensor, scores: torch.Tensor, logits: torch.Tensor) -> bool:
        """Append one token per row; True when every row has stopped."""
        self.ids = torch.cat([self.ids, self.mask_finished(tokens)[:, None]], dim=-1)
        if self.scores is not None:
            self.scores += (scores,)
        if self.logits is not None:
            self.logits += (logits,)
        self.unfinished &= ~self.stopping_criteria(self.ids, self.scores).to(self.unfinished.device)
        return not bool(self.unfinished.any())


def _process(
    logits_processor: LogitsProcessorList, window_ids: torch.LongTensor, logits: torch.Tensor, base: int
) -> torch.Tensor:
    """Apply the processors at each window position with the prefix AR would have at that step."""
    if len(logits_processor) == 0:
        return logits
    return torch.stack(
        [logits_processor(window_ids[:, : base + i], logits[:, i].clone()) for i in range(logits.shape[1])], dim=1
    )


def jacobi_generate(
    model: Any,
    input_ids: torch.LongTensor,
    logits_processor: LogitsProcessorList | None = None,
    stopping_criteria: StoppingCriteriaList | None = None,
    generation_config: Any = None,
    horizon: int | None = None,
    init: InitSpec = "random",
    init_token_ids: Sequence[int] | torch.Tensor | None = None,
    seed: int | None = None,
    generator: torch.Generator | None = None,
    **model_kwargs: Any,
) -> JacobiDecoderOnlyOutput | torch.LongTensor:
    """Greedy decoding by Jacobi iteration; pass as ``model.generate(..., custom_generate=jacobi_generate)``.

    horizon: block size n (default: all new tokens in one block). init: "random" (uniform over
    ``init_token_ids``, default the whole vocabulary), "pad", "repeat", a LongTensor of guesses per
    generated position (warm start) or a callable ``fn(sequence, n)``. seed / generator make the
    random guesses reproducible; they never change the output, only the number of passes.
    """
    start = time.perf_counter()
    generation_config = generation_config if generation_config is not None else model.generation_config
    check_generation_config(generation_config)
    logits_processor = logits_processor if logits_processor is not None else LogitsProcessorList()
    stopping_criteria = stopping_criteria if stopping_criteria is not None else StoppingCriteriaList()
    key = cache_key(model_kwargs)
    if model_kwargs.get(key) is None:
        raise ValueError("decoding='jacobi' needs a KV cache: call generate with use_cache=True (the default)")

    out = _Output(input_ids, stopping_criteria, generation_config)
    horizon = check_horizon(horizon, out.remaining)
    stats = JacobiStats(horizon=horizon)

    outputs, model_kwargs = prefill(model, input_ids, generation_config, model_kwargs)
    model_kwargs.pop("logits_to_keep", None)
    cache = output_cache(outputs)
    cache = cache if cache is not None else model_kwargs[key]
    model_kwargs[key] = cache
    past = cache_length(cache)
    raw = outputs.logits[:, -1].to(dtype=torch.float32, copy=True)
    del outputs
    scores = logits_processor(out.ids, raw.clone()) if len(logits_processor) else raw
    done = out.emit(scores.argmax(-1), scores, raw)
    stats.prefill_time_s = time.perf_counter() - start

    guess = make_initial_guess(
        init,
        vocab_size=raw.shape[-1],
        pad_token_id=_pad_id(generation_config),
        init_token_ids=init_token_ids,
        generator=generator,
        seed=seed,
    )
    if not prepare_for_rollback(cache, past + out.remaining + horizon + 1) and horizon > 1:
        warnings.warn(
            f"this {type(cache).__name__} (e.g. a sliding-window cache longer than its window) cannot roll back "
            "rejected guesses on this transformers release; decoding='jacobi' falls back to one token per pass "
            "(plain autoregressive steps, same output). transformers >= 5.27 rolls such caches back.",
            RuntimeWarning,
            stacklevel=2,
        )
        horizon = 1
        stats.fell_back_to_autoregressive = True

    while not done and out.remaining > 0:
        n = min(horizon, out.remaining)
        block = guess(out.ids, out.prompt_length, n).to(input_ids.device)
        last_change = torch.zeros(block.shape, dtype=torch.long, device=block.device)
        counted = torch.zeros(block.shape, dtype=torch.bool, device=block.device)
        solved = passes = 0
        while solved < n and not done:
            r = n - solved
            base = out.ids.shape[1]
            window_ids = torch.cat([out.ids, block[:, : r - 1]], dim=-1)
            step = model(**window_inputs(model, window_ids, r, past, model_kwargs), return_dict=True)
            passes += 1
            raw = step.logits[:, -r:].to(dtype=torch.float32)
            del step
            scores = _process(logits_processor, window_ids, raw, base)
            new = out.mask_finished(scores.argmax(-1))
            accept = torch.where(out.unfinished, accepted_length(block[:, : r - 1], new[:, : r - 1]), r)
            commit = int(accept.min())
            changed = new != block
            last_change[:, solved:] = torch.where(changed, passes, last_change[:, solved:])
            emitted = 0
            while emitted < commit and not done:
                counted[:, solved + emitted] = out.unfinished
                done = out.emit(new[:, emitted], scores[:, emitted], raw[:, emitted])
                emitted += 1
            stats.accepted_per_iteration.append(emitted)
            model_kwargs[key] = cache = rollback(cache, past + r, past + emitted)
            model_kwargs = extend_kwargs(model_kwargs, emitted)
            past += emitted
            block = new[:, emitted:]
            solved += emitted
        stats.iterations.append(passes)
        stats.forward_passes += passes
        stats.fixed_tokens += count_fixed(last_change, counted)

    stats.new_tokens = out.ids.shape[1] - out.prompt_length
    stats.wall_time_s = time.perf_counter() - start
    if not generation_config.return_dict_in_generate:
        return out.ids
    return _as_output(out, cache, key, stats)


def _pad_id(generation_config: Any) -> int | None:
    for name in ("pad_token_id", "eos_token_id"):
        value = getattr(generation_config, name, None)
        if isinstance(value, (list, tuple)):
            value = value[0] if value else None
        if isinstance(value, torch.Tensor):
            value = int(value.flatten()[0]) if value.numel() else None
        if value is not None:
            return int(value)
    return None


def _as_output(out: _Output, cache: Any, key: str, stats: JacobiStats) -> JacobiDecoderOnlyOutput:
    fields = JacobiDecoderOnlyOutput.__dataclass_fields__
    cache_field = next((name for name in (key, "past_key_values", "cache") if name in fields), None)
    extra = {cache_field: cache} if cache_field else {}
    return JacobiDecoderOnlyOutput(sequences=out.ids, scores=out.scores, logits=out.logits, jacobi=stats, **extra)
