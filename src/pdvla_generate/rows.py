"""Per-row progress for batches: each row commits its own accepted prefix.

The joint loop (``fixed_point.solve_blocks``) moves the whole batch by what every unfinished row
agrees on, so a batch runs at its slowest row in every pass, and feeds every row the whole open
window. Here each row keeps its own count ``c`` of converged tokens in the block and is fed only
its own open positions; the pass is as wide as the widest row (narrower rows are padded on the
right, which a causal model never looks at). Rows that are done (their final block converged, or
their EOS committed) leave the batch, so a pass costs what the unfinished rows need.

The cache stays one tensor per layer with one write offset for all rows. After a pass every row
keeps the slots of its accepted tokens; the slots of a row's rejected guesses, up to the longest
accepted run of the pass, stay in the cache as holes that the 2-D attention mask hides, and each
row gets explicit position ids that skip them. That is how left padding already works, so the
model sees the same keys at the same positions as in greedy decoding. It needs models whose
positions come from ``position_ids`` (rotary or learned absolute embeddings) and caches without
sliding windows or recurrent state; :func:`per_row_reason` says why a model decodes jointly.
"""

from __future__ import annotations

from typing import Any, Protocol

import torch
import transformers
from packaging.version import Version
from transformers.generation.logits_process import LogitsProcessorList

from .acceptance import Acceptance
from .cache import cache_length, holds_recurrent_state, is_cross_attention, is_sliding, rollback
from .compat import forward_takes, multimodal_rope, window_inputs
from .fixed_point import Output, accepted_length, process_window
from .guesses import InitialGuess, Refiner
from .stats import JacobiStats, count_fixed
from .support import window_errors
from .width import WidthPolicy

__all__ = [
    "ROWS_REFUSED",
    "ROWS_REFUSED_BEFORE",
    "RowForward",
    "RowModel",
    "per_row_reason",
    "row_family_reason",
    "solve_rows",
]

RELEASE = Version(transformers.__version__)

# what a window may carry besides the tokens; anything else per row (token types, cross-attention
# states, 3-D positions) would have to follow the rows and their holes, so such models decode jointly
_WINDOW_INPUTS = {
    "input_ids",
    "attention_mask",
    "position_ids",
    "cache_position",
    "cache",
    "past_key_values",
    "use_cache",
    "logits_to_keep",
    "return_dict",
    "output_attentions",
    "output_hidden_states",
    "next_sequence_length",
    "is_first_iteration",
}


# positions or masks these families build their own way, so holes in the cache change their output
# (found by ``scripts/architecture_sweep.py --rows``: exact jointly, silently wrong row by row)
ROWS_REFUSED = {
    "git": "its image-prefix attention mask is built from the sequence length, not from the 2-D mask",
    **dict.fromkeys(
        ("kosmos-2", "kosmos_2_text_model", "kosmos-2.5", "kosmos_2_5_text_model"),
        "its image-token position mask follows the sequence, not the rows",
    ),
    "hyperclovax_vision_v2": "its multimodal positions are its own, not the position ids it is given",
    "ovis2_5": "its multimodal positions are its own, not the position ids it is given",
}


# holes may take this share of the cache before :meth:`RowForward.compact` squeezes them out (attention reads
# them all; a copy of the cache costs about one pass)
COMPACT_WASTE = 0.25


# families whose own masks ignored the holes on older releases (found by the --rows sweep there)
ROWS_REFUSED_BEFORE = {
    "paligemma": ("5.27", "its prefix-LM mask over a multi-token window ignores the holes before transformers 5.27"),
    "ctrl": ("5", "its 4.x attention mask over a multi-token window ignores the holes"),
}


def row_family_reason(model: Any, batch: int) -> str | None:
    """Why a batch of this model cannot progress row by row whatever its cache (None: it can)."""
    if batch < 2:
        return "one row"
    if getattr(model.config, "is_encoder_decoder", False):
        return "an encoder-decoder model"
    if (model_type := getattr(model.config, "model_type", None)) in ROWS_REFUSED:
        return f"{model_type}: {ROWS_REFUSED[model_type]}"
    if model_type in ROWS_REFUSED_BEFORE and RELEASE < Version(ROWS_REFUSED_BEFORE[model_type][0]):
        return f"{model_type}: {ROWS_REFUSED_BEFORE[model_type][1]}"
    return None


def per_row_reason(
    model: Any, model_kwargs: dict, key: str, batch: int, past: int, device: torch.device | str
) -> str | None:
    """Why this call cannot decode row by row (None when it can); ``device``: where the inputs are."""
    cache = model_kwargs.get(key)
    layers = list(getattr(cache, "layers", []) or [])
    if (reason := row_family_reason(model, batch)) is not None:
        return reason
    if not layers or not hasattr(cache, "batch_select_indices") or "Static" in type(cache).__name__:
        return f"a {type(cache).__name__} (rows need a dynamic cache whose rows can be dropped)"
    if any(getattr(layer, "keys", None) is None for layer in layers) or cache_length(cache) != past:
        return "a cache that does not hold the prompt (the model re-reads the whole sequence)"
    if any(is_sliding(layer) for layer in layers):
        return "sliding-window attention (holes in the cache would shift the window)"
    if any(holds_recurrent_state(layer) for layer in layers):
        return "recurrent state (it cannot skip the holes)"
    if not forward_takes(type(model), "position_ids"):
        return f"{type(model).__name__}.forward takes no position_ids (positions would count the holes)"
    if multimodal_rope(model):
        return "multimodal rotary positions (get_rope_index)"
    for name in ("token_type_ids", "mm_token_type_ids"):
        if model_kwargs.get(name) is not None:
            return f"per-token {name}"
    if (pos := model_kwargs.get("position_ids")) is not None and pos.dim() != 2:
        return "position ids that are not one per token"
    sequence = torch.zeros(batch, past + 1, dtype=torch.long, device=device)
    probe = window_inputs(model, sequence, 1, past, model_kwargs)  # builds inputs, runs nothing
    extra = sorted(k for k, v in probe.items() if v is not None and k not in _WINDOW_INPUTS)
    if extra:
        return f"step inputs {extra} that would have to follow the rows"
    return None


class RowModel(Protocol):
    """What :func:`solve_rows` drives: :class:`RowForward` (eager) or ``static_rows.StaticRows`` (fixed shapes)."""

    rows: torch.LongTensor

    def run(self, tokens: torch.LongTensor) -> torch.Tensor: ...

    def keep(self, accepted: torch.LongTensor, fed: int, longest: int | None = None) -> None: ...

    def select(self, keep: torch.Tensor) -> None: ...


class RowForward:
    """The model's forward over ragged rows on a cache with holes (see the module docstring).

    ``rows`` lists which rows of the call's batch the cache holds, in order; ``mask`` says which
    cache slots each of them may attend to and ``next_position`` is the position id of its next token.
    ``device`` is the inputs' device, not ``model.device``: that is ``meta`` under accelerate's offloading.
    """

    def __init__(self, model: Any, key: str, model_kwargs: dict, past: int, device: torch.device | str) -> None:
        self.model = model
        self.key = key
        kwargs = dict(model_kwargs)
        mask = kwargs.pop("attention_mask", None)
        batch = _batch_of(kwargs[key], mask)
        self.mask = (torch.ones(batch, past, device=device) if mask is None else mask[:, :past].to(device)).long()
        positions = kwargs.pop("position_ids", None)
        if positions is not None:
            self.next_position = positions[:, -1].to(device).long() + 1
        else:
            self.next_position = self.mask.sum(-1)  # generate's cumsum(mask) - 1, one past the last real token
        self.kwargs = kwargs
        self.slots = past
        self.rows = torch.arange(batch, device=device)

    @property
    def cache(self) -> Any:
        return self.kwargs[self.key]

    def run(self, tokens: torch.LongTensor) -> torch.Tensor:
        """Logits ``[b, W, vocab]`` for ``tokens[b, j]`` at position ``next_position[b] + j``."""
        width = tokens.shape[1]
        sequence = torch.cat([tokens.new_zeros(tokens.shape[0], self.slots), tokens], dim=1)
        kwargs = {**self.kwargs, "attention_mask": self.mask}
        inputs = window_inputs(self.model, sequence, width, self.slots, kwargs)
        inputs["position_ids"] = self.next_position[:, None] + torch.arange(width, device=tokens.device)
        with window_errors(self.model, width):
            logits = self.model(**inputs, return_dict=True).logits[:, -width:]
        self.slots += width
        return logits

    def keep(self, accepted: torch.LongTensor, fed: int, longest: int | None = None) -> None:
        """Keep each row's first ``accepted[b]`` slots of the last pass (``fed`` wide); the rest become holes.
        ``longest``: ``accepted.max()`` when the caller has read it already."""
        longest = int(accepted.max()) if longest is None else longest
        self.kwargs[self.key] = rollback(self.cache, self.slots, self.slots - fed + longest)
        self.slots += longest - fed
        kept = torch.arange(longest, device=accepted.device)[None, :] < accepted[:, None]
        self.mask = torch.cat([self.mask, kept.long()], dim=1)
        self.next_position = self.next_position + accepted
        self.compact()

    def compact(self) -> None:
        """Squeeze the holes out once they are more than ``COMPACT_WASTE`` of the cache.

        Each row's kept slots move, in order, to the right end; the rows that hold fewer are left-padded,
        as generate pads prompts. Keys keep their rotary positions, so nothing else changes.
        """
        longest = int(self.mask.sum(-1).max())
        if self.slots - longest <= COMPACT_WASTE * self.slots:
            return
        order = torch.sort(self.mask, dim=1, stable=True)  # holes first, kept slots after, in their order
        index = order.indices[:, self.slots - longest :]
        for layer in (layer for layer in self.cache.layers if not is_cross_attention(layer)):
            layer.keys = _gather_slots(layer.keys, index)
            layer.values = _gather_slots(layer.values, index)  # its own width: latent attention's differs
        self.mask = order.values[:, self.slots - longest :].contiguous()
        self.slots = longest

    def select(self, keep: torch.Tensor) -> None:
        """Drop the rows not in ``keep`` (a bool mask over the rows held) from the cache and the batch."""
        if bool(keep.all()):
            return
        index = keep.nonzero().view(-1)
        self.cache.batch_select_indices(index)
        self.mask = self.mask[index]
        self.next_position = self.next_position[index]
        self.rows = self.rows[index]

    def run_and_forget(self, width: int) -> None:
        """One pass of ``width`` filler tokens per row, then rolled back (to time a pass; changes nothing)."""
        tokens = torch.zeros(len(self.rows), width, dtype=torch.long, device=self.mask.device)
        self.run(tokens)
        self.keep(torch.zeros(len(self.rows), dtype=torch.long, device=self.mask.device), width)
        if self.mask.device.type == "cuda":
            torch.cuda.synchronize(self.mask.device)


def _gather_slots(states: torch.Tensor, index: torch.LongTensor) -> torch.Tensor:
    """``states[b, :, index[b, j], :]`` for a cache tensor ``[batch, heads, slots, width]``."""
    return states.gather(2, index[:, None, :, None].expand(-1, states.shape[1], -1, states.shape[-1]))


def _batch_of(cache: Any, mask: torch.Tensor | None) -> int:
    if mask is not None:
        return int(mask.shape[0])
    layer = cache.layers[0]
    return int(layer.keys.shape[0])


def solve_rows(
    out: Output,
    model: RowModel,
    *,
    horizon: int,
    guess: InitialGuess,
    logits_processor: LogitsProcessorList,
    stats: JacobiStats,
    refine: Refiner | None = None,
    width: WidthPolicy | None = None,
    acceptance: Acceptance | None = None,
) -> None:
    """Decode until ``out`` stops or is full, each row at its own pace, block after block.

    Blocks start at the same generated index for every row, so the stopping criteria and the
    guesses act as in the joint loop; inside a block row ``b`` has converged ``done[b]`` tokens and
    is fed the token before its first open one plus its open guesses (at most ``width``'s choice).
    A row leaves the batch once it committed its EOS, or converged the last block; a row that
    converged an earlier block waits (fed nothing it keeps) until the block is committed to ``out``.
    """
    device = out.ids.device
    while out.remaining > 0 and bool(out.unfinished.any()):
        model.select(out.unfinished[model.rows])
        n = min(horizon, out.remaining)
        state = _Block(out, model.rows, guess(out.ids, out.prompt_length, n).to(device), final=n == out.remaining)
        while state.step(model, logits_processor, stats, width, acceptance):
            if refine is not None:
                state.refine(refine, out)
        stats.iterations.append(state.passes)
        stats.forward_passes += state.passes
        state.commit(out, stats)
    stats.new_tokens = out.new_tokens


class _Block:
    """One block's progress per row: the guesses, how many tokens each row converged, who is still fed."""

    def __init__(self, out: Output, rows: torch.LongTensor, guesses: torch.LongTensor, final: bool) -> None:
        self.n = guesses.shape[1]
        self.final = final
        self.rows = rows  # rows of the call held at the start of the block
        self.committed = out.ids  # the whole batch's ids up to the block
        self.prefix = out.ids[rows]
        self.pad = out.pad_id
        self.block = guesses[rows]
        self.done = torch.zeros(len(rows), dtype=torch.long, device=rows.device)
        self.ended = torch.zeros(len(rows), dtype=torch.bool, device=rows.device)
        self.held = torch.ones(len(rows), dtype=torch.bool, device=rows.device)  # still in the model's batch
        self.last_change = torch.zeros_like(self.block)
        self.eos = out.eos_ids
        self.passes = 0
        # what the loop reads on the host, refreshed by each pass's one read (see ``_read``)
        self.widest, self.leaving_rows, self.held_rows = self.n, 0, len(rows)
        self.done_span = (0, 0)
        self.live: torch.LongTensor | None = None

    def open(self) -> torch.LongTensor:
        return (self.n - self.done) * (~self.ended).long()

    def step(
        self,
        model: RowModel,
        processors: LogitsProcessorList,
        stats: JacobiStats,
        width: Any,
        acceptance: Acceptance | None = None,
    ) -> bool:
        """One pass over the rows still open; False once none is.

        Rows that are done leave in groups of at least a quarter of the rows held: dropping rows copies
        the cache, keeping a done row costs its share of every later pass. What the loop needs on the host
        (the widest open row, how many rows may leave, the longest accepted run) comes in one read per pass.
        """
        if self.leaving_rows and (4 * self.leaving_rows >= self.held_rows or self.widest == 0):
            leaving = self._leaving(self.open())
            model.select(~leaving[self.held])
            self.held &= ~leaving
            self.held_rows -= self.leaving_rows
            self.leaving_rows, self.live = 0, None
        if self.widest == 0:
            return False
        if self.live is None:
            self.live = self.held.nonzero().view(-1)  # a read only when rows have left
        live = self.live
        open_ = self.open()[live]
        fed = open_ if width is None else width.cap(open_, self.passes, self.widest)
        wide = self.widest if width is None else min(self.widest, width.current)
        done = self.done[live]
        block = self.block[live]
        steps = torch.arange(wide, device=block.device)[None, :]
        index = done[:, None] + steps  # block position each fed token predicts
        before = torch.cat([self.prefix[live, -1:], block], dim=1)  # before[:, j]: the token ahead of position j
        tokens = before.gather(1, index.clamp(max=self.n))
        raw = model.run(tokens).to(dtype=torch.float32)
        self.passes += 1
        stats.tokens_fed += tokens.numel()
        scores = raw
        if len(processors):
            full = self._full(self.block, self.pad)
            scores = _scores(processors, self.committed, full, self.rows[live], raw, done, self.done_span)
        new = scores.argmax(-1)
        if acceptance is not None and wide > 1:
            fed_guess = steps[:, 1:] < fed[:, None]  # the rest are scratch columns, not guesses
            guesses = torch.where(fed_guess, tokens[:, 1:], new[:, :-1])
            new = torch.cat([acceptance(guesses, new[:, :-1]), new[:, -1:]], dim=1)
        accept = torch.minimum(accepted_length(tokens[:, 1:], new[:, :-1]), fed)
        if width is not None:
            width.observe(self.passes, fed, accept)
        target = torch.where(steps < fed[:, None], index, self.n)  # what is not fed lands in a scratch column
        padded = torch.cat([block, block[:, :1]], dim=1)
        changed = padded.gather(1, target) != new
        self.block[live] = padded.scatter(1, target, new)[:, : self.n]
        history = torch.cat([self.last_change[live], self.last_change[live, :1]], dim=1)
        marks = torch.where(changed, self.passes, history.gather(1, target))
        self.last_change[live] = history.scatter(1, target, marks)[:, : self.n]
        if self.eos is not None:
            self.ended[live] |= (torch.isin(new, self.eos) & (steps < accept[:, None])).any(-1)
        self.done[live] = done + accept
        longest, fewest = self._read(accept, fed)
        model.keep(accept, wide, longest)
        stats.accepted_per_iteration.append(fewest)
        return self.widest > 0

    def _leaving(self, open_: torch.LongTensor) -> torch.BoolTensor:
        """Held rows that may leave: their EOS is committed, or the final block converged."""
        return (self.ended | ((open_ == 0) & self.final)) & self.held

    def _read(self, accept: torch.LongTensor, fed: torch.LongTensor) -> tuple[int, int]:
        """The pass's one host read: its longest and shortest accepted runs (over the rows fed), and for the next
        pass the widest open row, how many rows may leave and the span of the live rows' converged tokens."""
        open_ = self.open()
        leaving = self._leaving(open_)
        done = self.done[self.live]
        fewest = torch.where(fed > 0, accept, self.n + 1).min()
        values = [accept.max(), fewest, open_.max(), leaving.sum(), done.min(), done.max()]
        longest, fewest, self.widest, self.leaving_rows, low, high = torch.stack(values).tolist()
        self.done_span = (low, high)
        return longest, fewest

    def refine(self, refine: Refiner, out: Output) -> None:
        """New guesses for the open positions from the prefix every row converged; converged tokens stay.

        The refiner sees the whole batch, as in the joint loop (finished rows: their padding).
        """
        start = int(self.done.min())
        block = self._full(self.block, self.pad)
        unsettled = self._full(self.last_change == self.passes, False)
        sequence = torch.cat([out.ids, block[:, :start]], dim=1)
        proposed = refine(sequence, out.prompt_length, block[:, start:], unsettled[:, start:])
        proposed = torch.cat([self.block[:, :start], proposed.to(self.block.device)[self.rows]], dim=1)
        open_ = torch.arange(self.n, device=self.block.device)[None, :] >= self.done[:, None]
        self.block = torch.where(open_, proposed, self.block)

    def _full(self, values: torch.Tensor, fill: Any) -> torch.Tensor:
        """``values`` of the rows held at the block's start, spread over the call's batch."""
        full = torch.full((self.committed.shape[0], self.n), fill, dtype=values.dtype, device=values.device)
        full[self.rows] = values
        return full

    def commit(self, out: Output, stats: JacobiStats) -> None:
        """Append the block (rows finished before it: padding) to ``out``, as AR would token by token."""
        emitted, running_at = out.commit_block(out.mask_finished(self._full(self.block, 0)))
        changes = self._full(self.last_change, 0)
        stats.fixed_tokens += count_fixed(changes[:, :emitted], running_at)


def _scores(
    processors: LogitsProcessorList,
    committed: torch.LongTensor,
    block: torch.LongTensor,
    live: torch.LongTensor,
    raw: torch.Tensor,
    done: torch.LongTensor,
    done_span: tuple[int, int],
) -> torch.Tensor:
    """Processed scores for the live rows' fed positions: the processors see the prefix AR would have there.

    Rows start at different block positions, so the scores are laid out by block position from the
    lowest open one and processed as one window over the whole batch (processors may hold per-row
    state), then read back per row. ``committed`` and ``block`` cover the batch, ``live`` picks rows;
    ``done_span`` brackets the live rows' ``done`` (read on the host with the pass's other values).
    """
    n = block.shape[1]
    start = done_span[0]
    wide, vocab = raw.shape[1], raw.shape[-1]
    span = min(n, done_span[1] + wide) - start
    offset = torch.arange(span, device=raw.device)[None, :] + start - done[:, None]  # row's output at each position
    aligned = raw.new_zeros(block.shape[0], span, vocab)
    aligned[live] = raw.gather(1, offset.clamp(0, wide - 1)[..., None].expand(-1, -1, vocab))
    window = torch.cat([committed, block], dim=1)
    processed = process_window(processors, window, aligned, committed.shape[1] + start)[live]
    back = (done[:, None] - start + torch.arange(wide, device=raw.device)[None, :]).clamp(max=span - 1)
    return processed.gather(1, back[..., None].expand(-1, -1, vocab))
