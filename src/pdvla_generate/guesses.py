"""Initial guesses for a Jacobi block.

Jacobi iteration converges to the greedy output from any starting point; a good guess only
makes it converge in fewer passes. Each strategy is one small class behind one call:
``guess(sequence, prompt_length, n) -> LongTensor[batch, n]``, the guesses for the ``n`` tokens
that follow ``sequence`` (which ends with the last token already known).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any, Protocol, Union, runtime_checkable

import torch

__all__ = [
    "InitialGuess",
    "RandomGuess",
    "PadGuess",
    "RepeatGuess",
    "WarmStartGuess",
    "CallableGuess",
    "PrefillGuess",
    "InitSpec",
    "make_initial_guess",
    "prefill_hidden",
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


@runtime_checkable
class PrefillGuess(Protocol):
    """An init that reads what the prefill computed: the hidden state the LM head turned into the first
    token's logits, ``[batch, hidden]`` (e.g. a learned guess head, ``guess_head.GuessHead``)."""

    def from_prefill(self, hidden: torch.Tensor) -> InitialGuess: ...


class HiddenCapture:
    """What :func:`prefill_hidden` caught: the LM head's input at the last position of its first call."""

    def __init__(self) -> None:
        self.hidden: torch.Tensor | None = None


@contextmanager
def prefill_hidden(model: Any, wanted: bool) -> Iterator[HiddenCapture]:
    """Catch the prefill's last hidden state for a :class:`PrefillGuess` (a no-op unless ``wanted``).

    The hook sits on the LM head's input, which every causal LM has, and removes itself after the
    first call, so no decoding pass (eager or compiled) ever runs with it.
    """
    capture = HiddenCapture()
    head = model.get_output_embeddings() if wanted else None
    if head is None:
        if wanted:
            raise ValueError(
                f"{type(model).__name__} has no output embeddings (get_output_embeddings() is None): "
                "a guess head reads the LM head's input, so it needs a model with an LM head"
            )
        yield capture
        return

    def hook(module: torch.nn.Module, args: tuple[Any, ...]) -> None:
        capture.hidden = args[0][:, -1].detach()
        handle.remove()

    handle = head.register_forward_pre_hook(hook)
    try:
        yield capture
    finally:
        handle.remove()


InitSpec = Union[str, torch.Tensor, PrefillGuess, Callable[[torch.LongTensor, int], torch.LongTensor], None]
INIT_NAMES = ("random", "pad", "repeat")


def make_initial_guess(
    init: InitSpec,
    *,
    vocab_size: int,
    pad_token_id: int | None,
    init_token_ids: Sequence[int] | torch.Tensor | None = None,
    generator: torch.Generator | None = None,
    seed: int | None = None,
    hidden: torch.Tensor | None = None,
) -> InitialGuess:
    """Turn the user's ``init`` into a guess strategy, validating token ids against the vocabulary.

    ``hidden``: the prefill's last hidden state, which a :class:`PrefillGuess` reads.
    """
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
    if isinstance(init, PrefillGuess):
        if hidden is None:
            raise ValueError(
                f"init={type(init).__name__} reads the prefill's hidden state, which this decoding path does not "
                "capture: use it through model.generate(decoding='jacobi', init=...) or VLAPolicy"
            )
        return init.from_prefill(hidden)
    if callable(init):
        return CallableGuess(init)
    raise TypeError(
        f"init must be a name {INIT_NAMES}, a LongTensor, a guess head or a callable, got {type(init).__name__}"
    )


def _check_ids(ids: torch.Tensor, vocab_size: int, what: str) -> None:
    bad = ids[(ids < 0) | (ids >= vocab_size)]
    if bad.numel():
        raise ValueError(
            f"{what} holds ids outside the vocabulary [0, {vocab_size}): {bad[:8].tolist()}; "
            "pass ids the model can emit (for a VLA, its action token ids)"
        )


# --------------------------------------------------------------------------------------------------
# between passes: better guesses for the still-open positions
# --------------------------------------------------------------------------------------------------


class Refiner(Protocol):
    """Rewrites the guesses for the open positions between two passes (Jacobi keeps the model's outputs).

    ``sequence`` ends with the last committed token; ``block[:, j]`` is the current guess for the
    token ``j`` places after it; ``changed`` marks the guesses the last pass changed (the unsettled
    ones). Any guess is safe: the output stays the greedy one, only the number of passes moves.
    """

    def __call__(
        self, sequence: torch.LongTensor, prompt_length: int, block: torch.LongTensor, changed: torch.BoolTensor
    ) -> torch.LongTensor: ...


def _generated_rows(sequence: torch.LongTensor, prompt_length: int) -> list[list[int]]:
    return sequence[:, prompt_length:].tolist()


class NgramPool:
    """Lookahead-style n-gram memory: continuations seen in earlier outputs and Jacobi trajectories.

    Keys are the last ``key_length`` tokens, and with ``positional=True`` also the index of the next
    generated token: in an action chunk position ``p`` is always dimension ``p mod D`` of step
    ``p // D``, so "what followed these tokens at this place last time" is a sharp guess. As a
    ``Refiner`` it replaces the unsettled guesses (``only_changed``) or all of them with the most
    recent continuation of the committed tokens; ``observe`` adds a generated sequence (the policy
    calls it with each chunk it decodes, so a pool lives across calls), and ``trajectories=True``
    also adds each Jacobi pass's outputs, as lookahead decoding does.
    """

    def __init__(
        self, key_length: int = 2, positional: bool = True, only_changed: bool = True, trajectories: bool = False
    ) -> None:
        if key_length < 1:
            raise ValueError(f"key_length must be >= 1, got {key_length}")
        self.key_length = key_length
        self.positional = positional
        self.only_changed = only_changed
        self.trajectories = trajectories
        self.table: dict[tuple, list[int]] = {}

    def _key(self, generated: Sequence[int], position: int) -> tuple | None:
        if position < self.key_length:
            return None
        context = tuple(generated[position - self.key_length : position])
        return (position, context) if self.positional else context

    def observe(self, generated: Sequence[int]) -> None:
        """Remember, for every position, what followed its key in ``generated`` (newest wins)."""
        generated = [int(t) for t in generated]
        for position in range(self.key_length, len(generated)):
            self.table[self._key(generated, position)] = generated[position:]

    def propose(self, generated: Sequence[int], n: int) -> list[int]:
        """Up to ``n`` guessed tokens to follow ``generated`` (empty when its key was never seen)."""
        key = self._key(generated, len(generated))
        return [] if key is None else self.table.get(key, [])[:n]

    def __call__(
        self, sequence: torch.LongTensor, prompt_length: int, block: torch.LongTensor, changed: torch.BoolTensor
    ) -> torch.LongTensor:
        out = block.clone()
        for row, generated in enumerate(_generated_rows(sequence, prompt_length)):
            proposal = self.propose(generated, block.shape[1])
            if proposal:
                width = len(proposal)
                guess = torch.as_tensor(proposal, dtype=block.dtype, device=block.device)
                use = changed[row, :width] if self.only_changed else torch.ones_like(changed[row, :width])
                out[row, :width] = torch.where(use, guess, block[row, :width])
            if self.trajectories:  # what Jacobi proposed here may be right elsewhere later
                self.observe(generated + block[row].tolist())
        return out


class StepExtrapolation:
    """Smooth-motion guesses for an action chunk: each unsettled token continues its own dimension.

    The token of dimension ``d`` at step ``k`` is guessed as ``2 * y[k-1, d] - y[k-2, d]`` (or
    ``y[k-1, d]`` with ``order=0``), clipped to the action ids, from the latest known values
    (committed tokens, then the current guesses, left to right); the end position gets the end
    token. Only for chunks laid out as ``m * D`` action tokens and an end token.
    """

    def __init__(
        self, action_dim: int, n_action_tokens: int, action_ids: tuple[int, int], end_token_id: int, order: int = 1
    ) -> None:
        if order not in (0, 1):
            raise ValueError(f"order must be 0 (repeat the last step) or 1 (linear), got {order}")
        self.action_dim = action_dim
        self.n_action_tokens = n_action_tokens
        self.low, self.high = action_ids
        self.end_token_id = end_token_id
        self.order = order

    def guess_at(self, known: list[int], position: int) -> int | None:
        if position == self.n_action_tokens:
            return self.end_token_id
        if position > self.n_action_tokens or position < self.action_dim:
            return None
        last = known[position - self.action_dim]
        if not self.low <= last <= self.high:
            return None
        before = known[position - 2 * self.action_dim] if position >= 2 * self.action_dim else last
        value = last if self.order == 0 or not self.low <= before <= self.high else 2 * last - before
        return min(max(value, self.low), self.high)

    def __call__(
        self, sequence: torch.LongTensor, prompt_length: int, block: torch.LongTensor, changed: torch.BoolTensor
    ) -> torch.LongTensor:
        rows = []
        for generated, guesses, unsettled in zip(_generated_rows(sequence, prompt_length), block.tolist(), changed):
            known = generated + guesses
            for j in range(block.shape[1]):
                if unsettled[j]:
                    value = self.guess_at(known, len(generated) + j)
                    if value is not None:
                        known[len(generated) + j] = value
            rows.append(known[len(generated) :])
        return torch.as_tensor(rows, dtype=block.dtype, device=block.device)
