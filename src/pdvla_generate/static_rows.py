"""Per-row progress on the fixed-shape path: each row of a batch commits its own prefix, compiled once.

The joint compiled loop (``static.StaticBlocks`` under ``fixed_point.solve_blocks``) moves a batch
by what every row agrees on, so it runs at its slowest row in every pass. Here every row keeps its
own progress as on the eager per-row path (``rows``), with what a compiled forward and a CUDA graph
need kept fixed: the batch never shrinks (a row that is done is fed filler, and what it writes is a
hole), every pass feeds one of the few widths of ``static.pass_widths`` (rows fed fewer tokens are
padded on the right, which a causal model never looks at) at one shared write offset, and the
attention mask over the whole static cache hides each row's rejected guesses. Explicit position
ids skip the holes, as they skip left padding, so a key carries the position greedy decoding gives
it. A static cache's attention reads every slot anyway, so holes cost nothing until the cache would
overflow; then :meth:`StaticRows.compact` moves each row's kept slots to the front, in place, so the
tensors (and the graphs captured over them) stay the same. The shapes are those of the joint path:
the same graphs serve both.
"""

from __future__ import annotations

from typing import Any

import torch

from .cache import is_cross_attention, rollback
from .static import StaticBlocks, static_length

__all__ = ["StaticRows"]


class StaticRows:
    """The interface of :class:`~pdvla_generate.rows.RowForward` (``rows``, ``mask``, ``run``, ``keep``,
    ``select``, ``run_and_forget``) over a :class:`~pdvla_generate.static.StaticBlocks`' fixed windows.

    ``rows`` lists the rows of the call still decoded (all of them stay in the forward's batch);
    ``past`` is the prefill's length, the write offset where the first pass starts.
    """

    def __init__(self, passes: StaticBlocks, past: int) -> None:
        self.passes = passes
        self.mask = passes.mask
        self.slots = past
        self.total = static_length(passes.cache)
        self.next_position = self.mask[:, :past].sum(-1)  # generate's cumsum(mask) - 1, one past the last real token
        self.rows = torch.arange(self.mask.shape[0], device=self.mask.device)
        self.steps = {w: torch.arange(w, device=self.mask.device)[None, :] for w in passes.widths}

    @property
    def cache(self) -> Any:
        return self.passes.cache

    def run(self, tokens: torch.LongTensor) -> torch.Tensor:
        """Logits ``[rows, W, vocab]`` for ``tokens[b, j]`` of held row ``b`` at position ``next_position + j``."""
        wide = tokens.shape[1]
        fed = self.passes.narrowest(wide)
        if self.slots + fed > self.total:
            self.compact()
        self.passes.fed = fed
        window = self.passes.windows[fed]
        if len(self.rows) == window.shape[0]:
            window[:, :wide] = tokens
        else:
            window[self.rows, :wide] = tokens
        self.mask[:, self.slots : self.slots + fed] = 1
        logits = self.passes.forward_window(self.next_position[:, None] + self.steps[fed], self.slots)
        self.slots += fed
        return logits[self.rows, :wide]  # a copy: a CUDA graph overwrites its output on the next replay

    def keep(self, accepted: torch.LongTensor, fed: int, longest: int | None = None) -> None:
        """Keep each held row's first ``accepted[b]`` slots of the last pass; the rest (done rows': all) are holes.
        ``longest``: ``accepted.max()`` when the caller has read it already."""
        kept = torch.zeros_like(self.next_position)
        kept[self.rows] = accepted
        written = self.passes.fed
        longest = int(kept.max()) if longest is None else longest
        start = self.slots - written
        self.passes.cache = rollback(self.cache, self.slots, start + longest)
        self.mask[:, start : start + longest] = (self.steps[written][:, :longest] < kept[:, None]).long()
        self.next_position += kept
        self.slots = start + longest

    def compact(self) -> None:
        """Move each row's kept slots, in order, to the front of the cache (the rows holding fewer are
        left-padded, as generate pads prompts); in place, so the cache keeps its tensors."""
        mask = self.mask[:, : self.slots]
        order = torch.sort(mask, dim=1, stable=True)  # holes first, kept slots after, in their order
        longest = int(mask.sum(-1).max())
        index = order.indices[:, self.slots - longest :]
        for layer in (layer for layer in self.cache.layers if not is_cross_attention(layer)):
            for states in (layer.keys, layer.values):  # values have their own width (latent attention)
                gathered = states[..., : self.slots, :].gather(
                    2, index[:, None, :, None].expand(-1, states.shape[1], -1, states.shape[-1])
                )
                states[..., :longest, :] = gathered
        self.mask[:, :longest] = order.values[:, self.slots - longest :]
        self.mask[:, longest:] = 1
        self.passes.cache = rollback(self.cache, self.slots, longest)
        self.slots = longest

    def select(self, keep: torch.Tensor) -> None:
        """Stop decoding the held rows not in ``keep`` (they stay in the batch, fed filler)."""
        self.rows = self.rows[keep]

    def run_and_forget(self, width: int) -> None:
        """One pass of ``width`` filler tokens per row, then rolled back (to time a pass; changes nothing)."""
        self.run(torch.zeros(len(self.rows), width, dtype=torch.long, device=self.mask.device))
        self.keep(torch.zeros(len(self.rows), dtype=torch.long, device=self.mask.device), width)
        if self.mask.device.type == "cuda":
            torch.cuda.synchronize(self.mask.device)
