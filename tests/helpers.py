"""Shared test utilities: cached tiny models and the AR-vs-Jacobi comparison."""

from __future__ import annotations

from collections.abc import Sequence
from functools import cache

import torch

import pdvla_generate as pg
from pdvla_generate.jacobi import JACOBI_KWARGS
from pdvla_generate.tiny import FIRST_REGULAR_ID, PAD_TOKEN_ID, build_tiny_model, tiny_inputs


@cache
def model(arch: str, dtype: torch.dtype = torch.float32, sharpness: float = 8.0, **kw):
    return pg.enable(build_tiny_model(arch, dtype=dtype, sharpness=sharpness, **kw))


def inputs(m, seed: int = 0, batch_size: int = 1, prompt_len: int = 8, padding: bool = False) -> dict:
    return tiny_inputs(m, batch_size=batch_size, prompt_len=prompt_len, seed=seed, padding=padding)


def ar_and_jacobi(m, kwargs: dict, max_new_tokens: int = 37, **jacobi_kwargs):
    """Greedy transformers generate and Jacobi on the same inputs, both as return-dict outputs."""
    common = dict(max_new_tokens=max_new_tokens, do_sample=False, return_dict_in_generate=True)
    extra = {k: jacobi_kwargs.pop(k) for k in list(jacobi_kwargs) if k not in JACOBI_KWARGS}
    ar = m.generate(**kwargs, **common, **extra)
    jac = m.generate(**kwargs, **common, **extra, decoding="jacobi", **jacobi_kwargs)
    return ar, jac


def same(ar, jac) -> bool:
    return ar.sequences.shape == jac.sequences.shape and torch.equal(ar.sequences, jac.sequences)


def answer_of(ar, prompt_length: int, max_new_tokens: int, pad: int = PAD_TOKEN_ID) -> torch.LongTensor:
    """AR's generated tokens ``[batch, max_new_tokens]``, padded after a stop the way finished rows are."""
    tokens = ar.sequences[:, prompt_length:]
    return torch.nn.functional.pad(tokens, (0, max_new_tokens - tokens.shape[1]), value=pad)


def first_index(tokens: torch.LongTensor, token_id: int) -> list[int | None]:
    """Per row, the first generated index holding ``token_id`` (None when absent)."""
    return [int(hits.nonzero()[0]) if hits.any() else None for hits in tokens == token_id]


class NearAnswer:
    """Guesses equal to a known greedy answer except at chosen generated positions (per row).

    A sharp random model commits one token per pass from random guesses. Fed these guesses as
    ``init`` (each block) and ``refine`` (between passes), every pass commits up to and including the
    next wrong cell, so the paths that only run when one pass commits several tokens are exercised in
    a pattern that :func:`expected_commits` predicts exactly.
    """

    def __init__(self, answer: torch.LongTensor, prompt_length: int, wrong: Sequence[Sequence[int]], vocab_size: int):
        self.prompt_length = prompt_length
        self.wrong = [sorted(set(cells)) for cells in wrong]
        self.guesses = answer.clone()
        for row, cells in enumerate(self.wrong):
            for cell in cells:
                self.guesses[row, cell] = _other_token(int(answer[row, cell]), vocab_size)

    def _at(self, generated: int, n: int) -> torch.LongTensor:
        index = torch.arange(generated, generated + n).clamp(max=self.guesses.shape[1] - 1)
        return self.guesses[:, index].clone()

    def init(self, sequence: torch.LongTensor, n: int) -> torch.LongTensor:
        return self._at(sequence.shape[1] - self.prompt_length, n).to(sequence.device)

    def refine(
        self, sequence: torch.LongTensor, prompt_length: int, block: torch.LongTensor, changed: torch.BoolTensor
    ) -> torch.LongTensor:
        return self._at(sequence.shape[1] - prompt_length, block.shape[1]).to(block.device)

    def options(self) -> dict:
        return {"init": self.init, "refine": self.refine}


def _other_token(token: int, vocab_size: int) -> int:
    """A regular id that is not ``token`` (pad and image ids are never generated)."""
    return FIRST_REGULAR_ID + (token - FIRST_REGULAR_ID + 1) % (vocab_size - 1 - FIRST_REGULAR_ID)


def expected_commits(
    wrong: Sequence[Sequence[int]],
    max_new_tokens: int,
    horizon: int,
    ends: Sequence[int | None] | None = None,
    scores: bool = False,
) -> list[int]:
    """Tokens each pass commits with :class:`NearAnswer` guesses (the prefill commits generated token 0).

    A pass starting at generated index ``s`` in a block ending at ``e`` commits through the first wrong
    cell of an unfinished row in ``[s, e - 2]`` (its output is right, the guess fed after it is not),
    else the whole rest of the block. A row whose EOS is at ``t`` is unfinished while ``s <= t``, and
    its guess after EOS (padding) never matches the model's real token there: a wrong cell at ``t + 1``.
    Decoding stops once every row has emitted its EOS. With ``scores`` (scores or logits returned) a pass
    also ends right after a row's EOS: AR feeds that row padding from there on, so the scores of its later
    positions need a pass that does too.
    """
    ends = list(ends) if ends is not None else [None] * len(wrong)
    cells = [(set(row) | ({end + 1} if end is not None else set()), end) for row, end in zip(wrong, ends)]
    stop = max_new_tokens if None in ends else min(max_new_tokens, max(ends) + 1)
    commits, start = [], 1
    while start < stop:
        block_end = start + min(horizon, max_new_tokens - start)
        while start < min(block_end, stop):
            active = [c for row, end in cells if end is None or start <= end for c in row if start <= c < block_end - 1]
            take = (min(active) - start + 1) if active else block_end - start
            take = min(take, stop - start)
            if scores:
                take = min([take] + [end - start + 1 for _, end in cells if end is not None and start <= end])
            commits.append(take)
            start += take
    return commits
