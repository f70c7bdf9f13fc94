"""Approximate acceptance, opt-in: fewer passes for output that is no longer greedy decoding's.

Exact Jacobi keeps a guess only when it equals the model's argmax at its position. The rules here also
keep guesses that are close, as Spec-VLA (relaxed acceptance) and CEED-VLA (early exit) do; the accepted
guess then stays in the prefix the later positions were computed from, so the pass's later outputs remain
valid and commit too. Each rule maps one pass's fed guesses and the model's outputs at the same positions
to the outputs the fixed-point loop commits (a guess replacing an output counts as a match), so exact
acceptance, every driver and every path (joint, row by row, compiled) stay one loop.

What a caller gets, stated per committed token, with "the greedy token" meaning the model's argmax given
the tokens committed before it (not greedy decoding's own chunk, which the accepted guesses may have left):

- :class:`BinTolerance` (``k``): every committed action token is within ``k`` bins of the greedy token,
  every other token equals it; ``k = 0`` is exact decoding, bit for bit.
- :class:`EarlyExit` (``changes``): a block ends at the first pass that changes fewer than ``changes`` of
  its fed guesses; those guesses are committed as they stand, so at most ``changes - 1`` tokens of each
  block differ from the greedy token (in bins: anything), the others equal it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import torch

__all__ = ["Acceptance", "BinTolerance", "EarlyExit", "bins_by_token", "check_acceptance"]


class Acceptance(Protocol):
    """``rule(guesses, outputs)``: ``guesses[:, i]`` was fed at the position whose model token is
    ``outputs[:, i]``; returns the outputs to commit (a position holding its guess is accepted)."""

    def __call__(self, guesses: torch.LongTensor, outputs: torch.LongTensor) -> torch.LongTensor: ...


def bins_by_token(action_token_ids: Sequence[int] | torch.Tensor, vocab_size: int) -> torch.LongTensor:
    """A ``[vocab_size]`` table: each action token id's bin (``action_token_ids[b]`` is bin ``b``), else -1."""
    ids = torch.as_tensor(action_token_ids, dtype=torch.long).view(-1)
    if len(ids) == 0 or int(ids.min()) < 0 or int(ids.max()) >= vocab_size:
        raise ValueError(f"action_token_ids must be ids in [0, {vocab_size}), got {len(ids)} ids")
    if len(set(ids.tolist())) != len(ids):
        raise ValueError("action_token_ids must be distinct: each bin has its own token")
    table = torch.full((vocab_size,), -1, dtype=torch.long)
    table[ids] = torch.arange(len(ids))
    return table


class BinTolerance:
    """Relaxed acceptance (approximate): a guessed action token is accepted when its bin is within
    ``tolerance`` of the bin the model chose at its position; other tokens must match exactly."""

    def __init__(self, action_token_ids: Sequence[int] | torch.Tensor, tolerance: int, vocab_size: int) -> None:
        if isinstance(tolerance, bool) or not isinstance(tolerance, int) or tolerance < 0:
            raise ValueError(f"bin tolerance must be an integer >= 0 (0 is exact decoding), got {tolerance!r}")
        self.tolerance = tolerance
        self.bins = bins_by_token(action_token_ids, vocab_size)

    def __call__(self, guesses: torch.LongTensor, outputs: torch.LongTensor) -> torch.LongTensor:
        if self.tolerance == 0:
            return outputs
        bins = self.bins.to(outputs.device)
        guessed, chosen = bins[guesses], bins[outputs]
        close = (guessed >= 0) & (chosen >= 0) & ((guessed - chosen).abs() <= self.tolerance)
        return torch.where(close, guesses, outputs)

    def __repr__(self) -> str:
        return f"BinTolerance(tolerance={self.tolerance}, bins={int((self.bins >= 0).sum())})"


class EarlyExit:
    """Early exit (approximate): when a pass changes fewer than ``changes`` of a row's fed guesses, that row
    keeps all of them, so its block is committed through the last one fed."""

    def __init__(self, changes: int) -> None:
        if isinstance(changes, bool) or not isinstance(changes, int) or changes < 1:
            raise ValueError(f"early exit needs a number of changed tokens >= 1, got {changes!r}")
        self.changes = changes

    def __call__(self, guesses: torch.LongTensor, outputs: torch.LongTensor) -> torch.LongTensor:
        settled = (guesses != outputs).sum(-1, keepdim=True) < self.changes
        return torch.where(settled, guesses, outputs)

    def __repr__(self) -> str:
        return f"EarlyExit(changes={self.changes})"


def check_acceptance(rule: object, do_sample: bool) -> None:
    """An acceptance rule is a callable; it relaxes greedy decoding and is refused with sampling."""
    if rule is None:
        return
    if not callable(rule):
        raise TypeError(f"acceptance must be a rule such as pg.BinTolerance(...) or pg.EarlyExit(...), got {rule!r}")
    if do_sample:
        raise ValueError("acceptance rules relax greedy decoding; with do_sample=True drop acceptance=")
