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
from transformers.generation.stopping_criteria import EosTokenCriteria, MaxLengthCriteria, StoppingCriteriaList

from .acceptance import Acceptance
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
    """The growing output: commits tokens as AR would, token by token, and applies the stopping criteria.

    The ids live in one preallocated buffer (``ids`` is a view of its filled part) so that a pass
    writes its window and its committed tokens in place instead of concatenating the sequence.
    """

    def __init__(
        self,
        input_ids: torch.LongTensor,
        stopping_criteria: StoppingCriteriaList,
        max_length: int,
        pad: torch.Tensor | None = None,
        keep_scores: bool = False,
        keep_logits: bool = False,
    ) -> None:
        self.prompt_length = self.length = input_ids.shape[1]
        self.max_length = int(max_length)
        self._buffer = input_ids.new_zeros(input_ids.shape[0], max(self.max_length, self.length) + 1)
        self._buffer[:, : self.length] = input_ids
        self.stopping_criteria = stopping_criteria
        self.pad = pad
        eos = [c.eos_token_id for c in stopping_criteria if hasattr(c, "eos_token_id")]
        self.has_eos = bool(eos)
        self.scores: tuple | None = () if keep_scores else None
        self.logits: tuple | None = () if keep_logits else None
        self.unfinished = torch.ones(input_ids.shape[0], dtype=torch.bool, device=input_ids.device)
        plain = all(isinstance(c, (MaxLengthCriteria, EosTokenCriteria)) for c in stopping_criteria)
        self._eos = torch.cat([torch.as_tensor(e).view(-1) for e in eos]).to(input_ids.device) if eos else None
        self.vectorised = plain and not self.keeps_outputs and (self._eos is None or pad is not None)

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
    def ids(self) -> torch.LongTensor:
        return self._buffer[:, : self.length]

    @property
    def keeps_outputs(self) -> bool:
        """Whether scores or logits are returned (they depend on what a finished row is fed, tokens do not)."""
        return self.scores is not None or self.logits is not None

    @property
    def pad_id(self) -> int:
        """The padding finished rows emit (0 without one)."""
        return int(self.pad) if self.pad is not None else 0

    @property
    def eos_ids(self) -> torch.Tensor | None:
        """The EOS ids of the stopping criteria (None without an EOS criterion)."""
        return self._eos

    @property
    def remaining(self) -> int:
        return self.max_length - self.length

    @property
    def new_tokens(self) -> int:
        return self.length - self.prompt_length

    def window(self, guesses: torch.LongTensor) -> torch.LongTensor:
        """The committed ids followed by ``guesses`` (written into the buffer past the committed end)."""
        end = self.length + guesses.shape[1]
        if end > self._buffer.shape[1]:
            grown = self._buffer.new_zeros(self._buffer.shape[0], end + self.max_length)
            grown[:, : self.length] = self.ids
            self._buffer = grown
        self._buffer[:, self.length : end] = guesses
        return self._buffer[:, :end]

    def mask_finished(self, tokens: torch.LongTensor) -> torch.LongTensor:
        """Finished rows emit padding, as in transformers' greedy loop."""
        if not self.has_eos or self.pad is None:
            return tokens
        keep = self.unfinished.view(-1, *([1] * (tokens.dim() - 1)))
        return torch.where(keep, tokens, self.pad.to(tokens.device))

    def emit(self, tokens: torch.LongTensor, scores: torch.Tensor, logits: torch.Tensor) -> bool:
        """Append one token per row; True when every row has stopped."""
        self.window(self.mask_finished(tokens)[:, None])
        self.length += 1
        if self.scores is not None:
            self.scores += (scores,)
        if self.logits is not None:
            self.logits += (logits,)
        self.unfinished &= ~self.stopping_criteria(self.ids, self.scores).to(self.unfinished.device)
        return not bool(self.unfinished.any())

    def commit(
        self, new: torch.LongTensor, accept: torch.LongTensor, scores: torch.Tensor, raw: torch.Tensor
    ) -> tuple[int, torch.Tensor, bool]:
        """Append the agreed prefix of one pass's tokens ``new`` ``[B, r]`` as AR would, one token at a time.

        ``accept``: tokens each row agrees on (``r`` for finished rows). Returns the number appended, which
        rows were still running when each was appended (``[B, appended]``) and whether every row stopped.
        With only length and EOS criteria this is one vectorised step and one device-to-host copy.
        """
        if self.vectorised:
            return self._commit_at_once(new, accept)
        commit = int(accept.min())
        running_at: list[torch.Tensor] = []
        done = False
        while len(running_at) < commit and not done:
            running = self.unfinished.clone()
            running_at.append(running)
            j = len(running_at) - 1
            done = self.emit(new[:, j], scores[:, j], raw[:, j])
            if self.keeps_outputs and bool((running & ~self.unfinished).any()):
                break  # a row just ended: AR feeds it padding from here, so its next scores need another pass
        return len(running_at), torch.stack(running_at, dim=1), done

    def commit_block(self, new: torch.LongTensor) -> tuple[int, torch.Tensor]:
        """Append a converged block ``[B, n]`` (vectorised outputs only): tokens appended, rows running at each."""
        emitted, running_at, _ = self._commit_at_once(
            new, torch.full_like(self.unfinished, new.shape[1], dtype=torch.long)
        )
        return emitted, running_at

    def _commit_at_once(self, new: torch.LongTensor, accept: torch.LongTensor) -> tuple[int, torch.Tensor, bool]:
        batch, r = new.shape
        running = self.unfinished
        if self._eos is not None:
            hit = torch.isin(new, self._eos) & running[:, None]
            first_eos = torch.where(hit.any(-1), hit.int().argmax(-1), r)
        else:
            first_eos = torch.full_like(accept, r)
        host = torch.cat([accept, first_eos, running.long()]).tolist()  # the pass's one device-to-host copy
        accepts, ends, alive = host[:batch], host[batch : 2 * batch], host[2 * batch :]
        commit = min(accepts)
        ending = [end for end, on in zip(ends, alive) if on]
        emitted = max(ending) + 1 if all(end < commit for end in ending) else commit  # AR stops once all rows have
        emitted = min(emitted, self.remaining)
        step = torch.arange(emitted, device=new.device)
        tokens = new[:, :emitted]
        if self._eos is not None:
            tokens = torch.where(step[None, :] > first_eos[:, None], self.pad.to(new.device), tokens)
        self.window(tokens)
        self.length += emitted
        running_at = running[:, None] & (step[None, :] <= first_eos[:, None])
        self.unfinished = running & (first_eos >= emitted)
        done = self.remaining <= 0 or all(not on or end < emitted for end, on in zip(ends, alive))
        if self.remaining <= 0:
            self.unfinished = torch.zeros_like(running)
        return emitted, running_at, done


def process_window(
    logits_processor: LogitsProcessorList, window_ids: torch.LongTensor, logits: torch.Tensor, base: int
) -> torch.Tensor:
    """Apply the processors at each window position with the prefix AR would have at that step.

    A processor with a ``process_window(window_ids, scores, base)`` method (scores ``[B, r, V]``,
    position i seeing the prefix ``window_ids[:, : base + i]``; it must not write in place) does the
    whole window at once; any other is called once per position.
    """
    if len(logits_processor) == 0:
        return logits
    if all(hasattr(p, "process_window") for p in logits_processor):
        for processor in logits_processor:
            logits = processor.process_window(window_ids, logits, base)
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
    acceptance: Acceptance | None = None,
) -> None:
    """Decode until ``out`` stops or is full, block after block of at most ``horizon`` tokens.

    ``past`` is the cache length after the prefill; the last token of ``out.ids`` is committed but
    not yet in the cache. Each pass feeds that token plus the unconverged guesses, commits the
    agreed prefix through ``out.emit`` (so stopping criteria act token by token, as in AR) and
    tells ``model`` to keep only the committed positions. ``refine`` may rewrite the guesses for
    the open positions between passes (``guesses.Refiner``); without it they are the model's outputs.
    ``acceptance`` (opt-in, approximate; see ``acceptance.py``) may keep fed guesses that differ from the outputs.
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
            base = out.length
            window_ids = out.window(block[:, : r - 1])
            raw = model.run(window_ids, r, past)[:, -r:].to(dtype=torch.float32)
            passes += 1
            stats.tokens_fed += raw.shape[0] * r
            scores = process_window(logits_processor, window_ids, raw, base)
            new = out.mask_finished(scores.argmax(-1))
            if acceptance is not None and r > 1:
                new = torch.cat([acceptance(block[:, : r - 1], new[:, : r - 1]), new[:, r - 1 :]], dim=1)
            accept = torch.where(out.unfinished, accepted_length(block[:, : r - 1], new[:, : r - 1]), r)
            changed = new != block
            last_change[:, solved:] = torch.where(changed, passes, last_change[:, solved:])
            emitted, running_at, done = out.commit(new, accept, scores, raw)
            counted[:, solved : solved + emitted] = running_at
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
