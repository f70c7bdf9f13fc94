"""The Jacobi fixed-point iteration, once, for every way of running a model.

Greedy decoding solves ``y_i = argmax p(y | y_<i, x)`` one token per forward pass. Jacobi
iteration guesses a whole block, runs one causal forward over it, and replaces every guess by
the model's argmax at its position. A token whose prefix is all correct is itself correct, so
each pass commits at least one token and the fixed point is the greedy output, reached in at
most n passes for a block of n (Gauss-Seidel across blocks when the horizon is shorter than
the output). Only the unconverged part of the block is fed again; the cache keeps the committed
prefix and forgets the rest.

The loop knows nothing about transformers' generate: a driver prefills the prompt its own way,
then hands :func:`solve_blocks` a :class:`BlockModel`, two callables over a warm KV cache ("run
these tokens, give me their logits" and "keep this many positions"). ``jacobi.jacobi_generate``
(the ``custom_generate`` hook) and ``openvla`` (a VLA whose forward refuses multi-token cached
input) are two such drivers; a policy that decodes outside generate (e.g. LeRobot's pi0_fast)
needs only a third ``BlockModel``.
"""

from __future__ import annotations

from typing import Any, Protocol

import torch
from transformers.generation.logits_process import LogitsProcessorList
from transformers.generation.stopping_criteria import StoppingCriteriaList

from .guesses import InitialGuess, Refiner
from .stats import JacobiStats, count_fixed

__all__ = ["BlockModel", "Output", "accepted_length", "emit_first", "process_window", "solve_blocks"]


class BlockModel(Protocol):
    """A model seen through its KV cache, as the fixed-point loop needs it.

    ``run(sequence, r, past)``: feed the last ``r`` tokens of ``sequence`` at positions
    ``past .. past + r - 1`` on a cache that holds ``past`` positions, return their raw logits
    ``[batch, r, vocab]`` (any float dtype). The cache then holds ``past + r`` positions.

    ``keep(past, fed, kept)``: the cache holds ``past + fed`` positions; forget all but the first
    ``past + kept`` and advance any per-token state (attention mask, position ids) by ``kept``.
    """

    def run(self, sequence: torch.LongTensor, r: int, past: int) -> torch.Tensor: ...

    def keep(self, past: int, fed: int, kept: int) -> None: ...


def accepted_length(guesses: torch.LongTensor, outputs: torch.LongTensor) -> torch.LongTensor:
    """Tokens committed by one pass, per row.

    ``guesses[:, i]`` was fed at window position i + 1 and ``outputs[:, i]`` is the model's token
    for that position given the window before it. The first output is always right (its prefix is
    committed); each further one is right while every earlier guess matched.
    """
    matches = (guesses == outputs).long()
    return 1 + matches.cumprod(dim=-1).sum(dim=-1)


class Output:
    """The growing output: appends tokens one at a time and applies the stopping criteria like AR does."""

    def __init__(
        self,
        input_ids: torch.LongTensor,
        stopping_criteria: StoppingCriteriaList,
        max_length: int,
        pad: torch.Tensor | None = None,
        keep_scores: bool = False,
        keep_logits: bool = False,
    ) -> None:
        self.ids = input_ids
        self.prompt_length = input_ids.shape[1]
        self.stopping_criteria = stopping_criteria
        self.max_length = int(max_length)
        self.pad = pad
        self.has_eos = any(hasattr(c, "eos_token_id") for c in stopping_criteria)
        self.scores: tuple | None = () if keep_scores else None
        self.logits: tuple | None = () if keep_logits else None
        self.unfinished = torch.ones(input_ids.shape[0], dtype=torch.bool, device=input_ids.device)

    @classmethod
    def for_generate(
        cls, input_ids: torch.LongTensor, stopping_criteria: StoppingCriteriaList, generation_config: Any
    ) -> Output:
        """Length limit, padding and returned fields as ``generation_config`` asks for them."""
        want = bool(generation_config.return_dict_in_generate)
        return cls(
            input_ids,
            stopping_criteria,
            generation_config.max_length,
            pad=getattr(generation_config, "_pad_token_tensor", None),
            keep_scores=want and bool(generation_config.output_scores),
            keep_logits=want and bool(generation_config.output_logits),
        )

    @property
    def keeps_outputs(self) -> bool:
        """Whether scores or logits are returned (they depend on what a finished row is fed, tokens do not)."""
        return self.scores is not None or self.logits is not None

    @property
    def remaining(self) -> int:
        return self.max_length - self.ids.shape[1]

    @property
    def new_tokens(self) -> int:
        return self.ids.shape[1] - self.prompt_length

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


def process_window(
    logits_processor: LogitsProcessorList, window_ids: torch.LongTensor, logits: torch.Tensor, base: int
) -> torch.Tensor:
    """Apply the processors at each window position with the prefix AR would have at that step."""
    if len(logits_processor) == 0:
        return logits
    return torch.stack(
        [logits_processor(window_ids[:, : base + i], logits[:, i].clone()) for i in range(logits.shape[1])], dim=1
    )


def emit_first(out: Output, logits_processor: LogitsProcessorList, last_logits: torch.Tensor) -> bool:
    """Commit the token the prefill predicts (its last position's logits); True when every row stopped."""
    raw = last_logits.to(dtype=torch.float32, copy=True)
    scores = logits_processor(out.ids, raw.clone()) if len(logits_processor) else raw
    return out.emit(scores.argmax(-1), scores, raw)


def solve_blocks(
    out: Output,
    model: BlockModel,
    *,
    past: int,
    horizon: int,
    guess: InitialGuess,
    logits_processor: LogitsProcessorList,
    stats: JacobiStats,
    refine: Refiner | None = None,
) -> None:
    """Decode until ``out`` stops or is full, block after block of at most ``horizon`` tokens.

    ``past`` is the cache length after the prefill; the last token of ``out.ids`` is committed but
    not yet in the cache. Each pass feeds that token plus the unconverged guesses, commits the
    agreed prefix through ``out.emit`` (so stopping criteria act token by token, as in AR) and
    tells ``model`` to keep only the committed positions. ``refine`` may rewrite the guesses for
    the open positions between passes (``guesses.Refiner``); without it they are the model's outputs.
    """
    done = not bool(out.unfinished.any())
    while not done and out.remaining > 0:
        n = min(horizon, out.remaining)
        block = guess(out.ids, out.prompt_length, n).to(out.ids.device)
        last_change = torch.zeros(block.shape, dtype=torch.long, device=block.device)
        counted = torch.zeros(block.shape, dtype=torch.bool, device=block.device)
        solved = passes = 0
        while solved < n and not done:
            r = n - solved
            base = out.ids.shape[1]
            window_ids = torch.cat([out.ids, block[:, : r - 1]], dim=-1)
            raw = model.run(window_ids, r, past)[:, -r:].to(dtype=torch.float32)
            passes += 1
            scores = process_window(logits_processor, window_ids, raw, base)
            new = out.mask_finished(scores.argmax(-1))
            accept = torch.where(out.unfinished, accepted_length(block[:, : r - 1], new[:, : r - 1]), r)
            commit = int(accept.min())
            changed = new != block
            last_change[:, solved:] = torch.where(changed, passes, last_change[:, solved:])
            emitted = 0
            while emitted < commit and not done:
                counted[:, solved + emitted] = out.unfinished
                running = out.unfinished.clone() if out.keeps_outputs else None
                done = out.emit(new[:, emitted], scores[:, emitted], raw[:, emitted])
                emitted += 1
                if running is not None and bool((running & ~out.unfinished).any()):
                    break  # a row just ended: AR feeds it padding from here, so its next scores need another pass
            stats.accepted_per_iteration.append(emitted)
            model.keep(past, r, emitted)
            past += emitted
            block = new[:, emitted:]
            solved += emitted
            if refine is not None and solved < n and not done:
                block = refine(out.ids, out.prompt_length, block, changed[:, emitted:]).to(block.device)
            block = out.mask_finished(block)
        stats.iterations.append(passes)
        stats.forward_passes += passes
        stats.fixed_tokens += count_fixed(last_change, counted)
    stats.new_tokens = out.new_tokens
