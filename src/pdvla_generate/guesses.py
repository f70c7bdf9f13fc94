"""Initial guesses for a Jacobi block.

Jacobi iteration converges to the greedy output from any starting point; a good guess only
makes it converge in fewer passes. Each strategy is one small class behind one call:
``guess(sequence, prompt_length, n) -> LongTensor[batch, n]``, the guesses for the ``n`` tokens
that follow ``sequence`` (which ends with the last token already known).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol, Union

import torch

__all__ = [
    "InitialGuess",
    "RandomGuess",
    "PadGuess",
    "RepeatGuess",
    "WarmStartGuess",
    "CallableGuess",
    "InitSpec",
    "make_initial_guess",
]


class InitialGuess(Protocol):
    def __call__(self, sequence: torch.LongTensor, prompt_length: int, n: int) -> torch.LongTensor: ...


class RandomGuess:
    """Uniform over ``token_ids`` (the paper: random action tokens), reproducible through ``generator``."""

    def __init__(self, token_ids: torch.LongTensor, generator: torch.Generator) -> None:
        if token_ids.numel() == 0:
            raise ValueError("init_token_ids is empty: give at least one token id to draw guesses from")
        self.token_ids = token_ids
        self.generator = generator

    def __call__(self, sequence: torch.LongTensor, prompt_length: int, n: int) -> torch.LongTensor:
        index = torch.randint(
            len(self.token_ids), (sequence.shape[0], n), generator=self.generator, device=self.generator.device
        )
        return self.token_ids.to(index.device)[index].to(sequence.device)


class PadGuess:
    """Every guess is one token (the pad token by default)."""

    def __init__(self, token_id: int) -> None:
        self.token_id = int(token_id)

    def __call__(self, sequence: torch.LongTensor, prompt_length: int, n: int) -> torch.LongTensor:
        return sequence.new_full((sequence.shape[0], n), self.token_id)


class RepeatGuess:
    """Every guess repeats the last known token (before any output: the last prompt token)."""

    def __call__(self, sequence: torch.LongTensor, prompt_length: int, n: int) -> torch.LongTensor:
        return sequence[:, -1:].expand(-1, n).clone()


class WarmStartGuess:
    """Guesses given per generated position, e.g. the unexecuted tail of the previous action chunk.

    ``tokens[:, j]`` is the guess for generated token ``j``; positions past its end repeat its last
    column, which for actions is "keep doing the last thing".
    """

    def __init__(self, tokens: torch.LongTensor) -> None:
        if tokens.dim() == 1:
            tokens = tokens.unsqueeze(0)
        if tokens.dim() != 2 or tokens.shape[1] == 0:
            raise ValueError(
                f"a warm-start init must be a LongTensor [batch, length>0] or [length], got {tuple(tokens.shape)}"
            )
        self.tokens = tokens.long()

    def __call__(self, sequence: torch.LongTensor, prompt_length: int, n: int) -> torch.LongTensor:
        start = sequence.shape[1] - prompt_length
        tokens = self.tokens.to(sequence.device)
        if tokens.shape[0] not in (1, sequence.shape[0]):
            raise ValueError(
                f"the warm-start init has {tokens.shape[0]} rows but the batch has {sequence.shape[0]}: "
                "give one row per prompt, or a single row for all"
            )
        index = torch.arange(start, start + n, device=sequence.device).clamp(max=tokens.shape[1] - 1)
        return tokens[:, index].expand(sequence.shape[0], -1).clone()


class CallableGuess:
    """A user function ``fn(sequence, n) -> LongTensor[batch, n]``."""

    def __init__(self, fn: Callable[[torch.LongTensor, int], torch.LongTensor]) -> None:
        self.fn = fn

    def __call__(self, sequence: torch.LongTensor, prompt_length: int, n: int) -> torch.LongTensor:
        out = torch.as_tensor(self.fn(sequence, n), device=sequence.device).long()
        if out.dim() == 1:
            out = out.unsqueeze(0).expand(sequence.shape[0], -1)
        if tuple(out.shape) != (sequence.shape[0], n):
            raise ValueError(
                f"the init callable returned shape {tuple(out.shape)}; "
                f"it must return [batch={sequence.shape[0]}, n={n}]"
            )
        return out


InitSpec = Union[str, torch.Tensor, Callable[[torch.LongTensor, int], torch.LongTensor], None]
INIT_NAMES = ("random", "pad", "repeat")


def make_initial_guess(
    init: InitSpec,
    *,
    vocab_size: int,
    pad_token_id: int | None,
    init_token_ids: Sequence[int] | torch.Tensor | None = None,
    generator: torch.Generator | None = None,
    seed: int | None = None,
) -> InitialGuess:
    """Turn the user's ``init`` into a guess strategy, validating token ids against the vocabulary."""
    if generator is None:
        generator = torch.Generator().manual_seed(0 if seed is None else int(seed))
    if init is None or (isinstance(init, str) and init == "random"):
        ids = torch.arange(vocab_size) if init_token_ids is None else torch.as_tensor(init_token_ids).long().flatten()
        _check_ids(ids, vocab_size, "init_token_ids")
        return RandomGuess(ids, generator)
    if isinstance(init, str):
        if init == "pad":
            if pad_token_id is None:
                raise ValueError("init='pad' needs a pad_token_id (or eos_token_id) in the generation config")
            _check_ids(torch.tensor([pad_token_id]), vocab_size, "pad_token_id")
            return PadGuess(pad_token_id)
        if init == "repeat":
            return RepeatGuess()
        raise ValueError(f"unknown init {init!r}: use one of {INIT_NAMES}, a LongTensor (warm start) or a callable")
    if isinstance(init, torch.Tensor):
        if init.dtype.is_floating_point or init.dtype == torch.bool:
            raise ValueError(f"a warm-start init must hold token ids (integer dtype), got {init.dtype}")
        _check_ids(init, vocab_size, "init")
        return WarmStartGuess(init)
    if callable(init):
        return CallableGuess(init)
    raise TypeError(f"init must be a name {INIT_NAMES}, a LongTensor or a callable, got {type(init).__name__}")


def _check_ids(ids: torch.Tensor, vocab_size: int, what: str) -> None:
    bad = ids[(ids < 0) | (ids >= vocab_size)]
    if bad.numel():
        raise ValueError(
            f"{what} holds ids outside the vocabulary [0, {vocab_size}): {bad[:8].tolist()}; "
            "pass ids the model can emit (for a VLA, its action token ids)"
        )
