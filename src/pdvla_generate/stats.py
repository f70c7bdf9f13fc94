"""What a Jacobi decode did, and the generate output that carries it."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import torch
from transformers.generation.utils import GenerateDecoderOnlyOutput, GenerateEncoderDecoderOutput

__all__ = ["JacobiStats", "JacobiDecoderOnlyOutput", "count_fixed", "last_stats", "remember"]

_LAST = "_pdvla_last_stats"


@dataclass
class JacobiStats:
    """Counters of one ``generate`` call.

    forward_passes: model calls after the prefill, summed over blocks (AR needs new_tokens - 1).
    iterations: passes per block (row by row: the slowest row's). fixed_tokens: tokens that were
    already right while an earlier token of their block was still wrong, and did not change
    afterwards (the paper's "fixed tokens"), summed over blocks and rows. accepted_per_iteration:
    tokens committed by each pass (row by row: by the row that committed fewest). tokens_fed: rows x
    window tokens over all passes (what the passes cost in compute). per_row: the batch was decoded
    row by row (``rows``); else ``joint_reason`` says why not. widths: with ``horizon="auto"``, the
    window each pass fed.
    """

    horizon: int
    forward_passes: int = 0
    iterations: list[int] = field(default_factory=list)
    fixed_tokens: int = 0
    accepted_per_iteration: list[int] = field(default_factory=list)
    new_tokens: int = 0
    wall_time_s: float = 0.0
    prefill_time_s: float = 0.0
    fell_back_to_autoregressive: bool = False
    tokens_fed: int = 0
    per_row: bool = False
    joint_reason: str | None = None
    widths: list[int] = field(default_factory=list)

    @property
    def blocks(self) -> int:
        return len(self.iterations)

    @property
    def tokens_per_pass(self) -> float:
        """Committed tokens per forward pass, the prefill included (AR: 1.0)."""
        return self.new_tokens / max(1, self.forward_passes + 1)

    def to_dict(self) -> dict:
        out = dataclasses.asdict(self)
        out["blocks"] = self.blocks
        return out


@dataclass
class JacobiDecoderOnlyOutput(GenerateDecoderOnlyOutput):
    """``GenerateDecoderOnlyOutput`` plus ``jacobi``, the :class:`JacobiStats` of the call."""

    jacobi: JacobiStats | None = None


@dataclass
class JacobiEncoderDecoderOutput(GenerateEncoderDecoderOutput):
    """``GenerateEncoderDecoderOutput`` plus ``jacobi``: what greedy returns for an encoder-decoder, and the stats."""

    jacobi: JacobiStats | None = None


def output_class(model: object) -> type:
    """The generate output an encoder-decoder or a decoder-only model returns, with the Jacobi stats."""
    config = getattr(model, "config", None)
    return JacobiEncoderDecoderOutput if getattr(config, "is_encoder_decoder", False) else JacobiDecoderOnlyOutput


def count_fixed(last_change: torch.Tensor, valid: torch.Tensor) -> int:
    """Fixed tokens of a block: right (for good) at an iteration where an earlier token was still wrong.

    ``last_change[b, j]`` is the iteration whose output last changed token j of the block (0: the
    initial guess was already right). Token j is right from ``last_change[b, j]`` on and its
    prefix is right from ``max(last_change[b, :j])`` on; it is fixed when the first comes earlier.
    ``valid`` masks rows that had finished.
    """
    prefix_right = torch.cummax(last_change, dim=-1).values
    prefix_right = torch.cat([torch.zeros_like(prefix_right[:, :1]), prefix_right[:, :-1]], dim=-1)
    return int(((last_change < prefix_right) & valid).sum())


def remember(model: object, stats: JacobiStats) -> None:
    """Keep the stats of the latest Jacobi call on the model, for callers that only see token ids."""
    try:
        setattr(model, _LAST, stats)
    except (AttributeError, TypeError):
        pass  # a model that refuses attributes simply has no last_stats


def last_stats(model: object) -> JacobiStats | None:
    """The :class:`JacobiStats` of the model's latest ``decoding="jacobi"`` call (e.g. inside OpenVLA's
    ``predict_action``, which returns only actions), or None before the first one."""
    return getattr(model, _LAST, None)
