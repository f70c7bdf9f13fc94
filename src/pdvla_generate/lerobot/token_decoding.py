"""Greedy action-token decoding by Jacobi iteration for LeRobot policies that run their own token loop.

A token-decoding LeRobot policy (pi0_fast today) prefills its prefix (images, prompt, state) and then
emits one action token per forward pass until an end-of-action marker, outside transformers' generate.
This module is the policy-independent half of an adapter: given the prefill's last logits and a
:class:`~pdvla_generate.fixed_point.BlockModel` over the prefilled cache, it runs the package's
fixed-point loop (``fixed_point.solve_blocks``) under the policy's own stopping rule and returns the
tokens in the policy's own layout. A new policy only writes its prefill and its BlockModel.
"""

from __future__ import annotations

import types

import torch
from transformers.generation.logits_process import LogitsProcessorList
from transformers.generation.stopping_criteria import StoppingCriteria, StoppingCriteriaList

from ..fixed_point import BlockModel, Output, emit_first
from ..jacobi import JacobiOptions, check_horizon, decode_blocks
from ..stats import JacobiStats

__all__ = ["DECODINGS", "BatchEndMarker", "check_decoding", "decode_action_tokens", "zero_filled"]

DECODINGS = ("jacobi", "autoregressive")


class BatchEndMarker(StoppingCriteria):
    """Every row stops once *every* row has emitted ``end_token_id`` (pi0_fast's batch-wide rule).

    Rows that ended early keep producing real tokens, as in the policy's loop; stopping them one by one
    would let the fixed-point loop commit unconverged tokens for them, which AR would never emit.
    """

    def __init__(self, end_token_id: int, prompt_length: int) -> None:
        self.end_token_id = int(end_token_id)
        self.prompt_length = int(prompt_length)

    def __call__(self, input_ids: torch.LongTensor, scores: torch.Tensor | None, **kwargs: object) -> torch.BoolTensor:
        ended = (input_ids[:, self.prompt_length :] == self.end_token_id).any(dim=-1)
        return ended.all().expand(input_ids.shape[0]).clone()


def check_decoding(decoding: str) -> str:
    """``decoding`` if it names a decoder: ``"jacobi"`` or the policy's own ``"autoregressive"`` loop."""
    if decoding not in DECODINGS:
        raise ValueError(f"unknown decoding {decoding!r}: use one of {DECODINGS}")
    return decoding


def zero_filled(tokens: torch.LongTensor, length: int) -> torch.LongTensor:
    """``tokens`` right-padded with zeros to ``length`` columns, as a loop that stopped early leaves its buffer."""
    out = tokens.new_zeros((tokens.shape[0], length))
    out[:, : tokens.shape[1]] = tokens[:, :length]
    return out


def decode_action_tokens(
    blocks: BlockModel,
    first_logits: torch.Tensor,
    prompt_ids: torch.LongTensor,
    *,
    past: int,
    max_new_tokens: int,
    end_token_id: int,
    options: JacobiOptions,
    pad_token_id: int | None = None,
    cache: object = None,
) -> tuple[torch.LongTensor, JacobiStats]:
    """The greedy tokens ``[batch, max_new_tokens]`` (zero-filled after the batch-wide stop) and the counters.

    ``first_logits`` are the prefill's last-position logits; ``past`` is the cache length after the prefill;
    ``prompt_ids`` only carries the batch size and the context that guesses may look at; ``pad_token_id``
    is the guess of ``init="pad"``. ``cache`` (when
    given) is checked for roll-back, falling back to one token per pass where it cannot forget guesses.
    """
    length = prompt_ids.shape[1]
    criteria = StoppingCriteriaList([BatchEndMarker(end_token_id, length)])
    out = Output(prompt_ids, criteria, length + max_new_tokens)
    horizon = check_horizon(options.horizon, max_new_tokens)
    stats = JacobiStats(horizon=horizon)
    processors = LogitsProcessorList()
    emit_first(out, processors, first_logits)
    config = types.SimpleNamespace(pad_token_id=pad_token_id)
    decode_blocks(out, blocks, options, stats, first_logits.shape[-1], config, processors, past, cache)
    return zero_filled(out.ids[:, length:], max_new_tokens), stats
