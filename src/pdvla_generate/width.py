"""``horizon="auto"``: how many tokens each row is fed per pass, from what a pass costs and what it commits.

A pass that feeds ``w`` tokens per row costs ``t(rows * w)`` seconds (flat while the device has spare
compute, then growing with the tokens) and commits ``r(w)`` tokens per row on average. The policy
feeds the width that minimises the expected seconds per committed token; ``w = 1`` is one token per
pass, which is plain AR. The window only
limits how far a pass looks ahead, so the output is the greedy one at every width.

``t`` is measured once per model, batch size and device on the live cache (a few passes that are
rolled back) and kept with the model; ``r`` is learnt from the passes themselves (each width is
tried first) and carried from call to call, whatever the batch size, since rows progress alone.
"""

from __future__ import annotations

import bisect
import statistics
import time
import weakref
from collections.abc import Callable, Sequence
from typing import Any, cast

import torch

__all__ = [
    "CallTimes",
    "CommitRates",
    "PassCost",
    "WidthPolicy",
    "candidate_widths",
    "known_policy",
    "measured_costs",
    "width_policy",
]

_POLICIES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def candidate_widths(horizon: int) -> list[int]:
    """1, 2, 4, ... below ``horizon``, then ``horizon`` itself."""
    widths, w = [], 1
    while w < horizon:
        widths.append(w)
        w *= 2
    return [*widths, horizon]


class PassCost:
    """Seconds per pass against the tokens it feeds, interpolated between measured points."""

    def __init__(self, tokens: Sequence[int], seconds: Sequence[float]) -> None:
        if len(tokens) == 0 or len(tokens) != len(seconds):
            raise ValueError("a pass cost needs as many timings as token counts, at least one")
        order = sorted(range(len(tokens)), key=lambda i: tokens[i])
        self.tokens = [int(tokens[i]) for i in order]
        self.seconds = [float(seconds[i]) for i in order]

    def __call__(self, tokens: int) -> float:
        xs, ys = self.tokens, self.seconds
        if tokens <= xs[0] or len(xs) == 1:
            return ys[0] if tokens <= xs[0] else ys[0] * tokens / xs[0]
        i = min(bisect.bisect_left(xs, tokens), len(xs) - 1)
        x0, x1, y0, y1 = xs[i - 1], xs[i], ys[i - 1], ys[i]
        return y0 + (y1 - y0) * (tokens - x0) / max(1, x1 - x0)  # beyond the last point: the last slope

    @classmethod
    def measure(
        cls, run_and_forget: Callable[[int], None], rows: int, widths: Sequence[int], repeats: int = 3
    ) -> PassCost:
        """Time ``run_and_forget(w)`` (one pass of ``w`` tokens per row, then rolled back) at each width."""
        seconds = []
        for w in widths:
            run_and_forget(w)  # the first call of a shape pays for allocation
            times = []
            for _ in range(repeats):
                start = time.perf_counter()
                run_and_forget(w)
                times.append(time.perf_counter() - start)
            seconds.append(min(times))
        return cls([rows * w for w in widths], seconds)

    def to_dict(self) -> dict[str, list]:
        return {"tokens": self.tokens, "seconds": self.seconds}


class CommitRates:
    """Tokens a row commits per pass at each window width, learnt from the calls themselves.

    A narrow window does not only commit less per pass: the positions it leaves out do not converge
    in parallel either, so the rate is measured per width rather than derived from one acceptance
    probability. Widths not yet seen get a mild prior (half the width, at least one token).
    """

    def __init__(self) -> None:
        self.committed: dict[int, float] = {}
        self.fed_rows: dict[int, float] = {}
        self.pending: dict[int, list[torch.Tensor]] = {}  # per pass [committed, fed rows], still on the device

    def rate(self, width: int) -> float:
        self._settle()
        prior_tokens, prior_rows = max(1.0, width / 2), 1.0
        return (self.committed.get(width, 0.0) + prior_tokens) / (self.fed_rows.get(width, 0.0) + prior_rows)

    def seen(self, width: int) -> float:
        """Row-passes observed at ``width`` (one token per pass always commits one: nothing to learn)."""
        self._settle()
        return float("inf") if width == 1 else self.fed_rows.get(width, 0.0)

    def observe(self, width: int, fed: torch.LongTensor, accepted: torch.LongTensor) -> None:
        """A pass capped at ``width`` fed ``fed[b]`` tokens to row b, which committed ``accepted[b]``; counted on
        the device and read when a width is next chosen (a pass then reads the device once, not three times)."""
        fed_rows = fed > 0
        counts = torch.stack([torch.where(fed_rows, accepted, 0).sum(), fed_rows.sum()])
        self.pending.setdefault(width, []).append(counts)

    def _settle(self) -> None:
        """Bring the passes observed since the last choice to the host, in one read."""
        if not self.pending:
            return
        widths = list(self.pending)
        device = self.pending[widths[0]][0].device
        totals = torch.stack([torch.stack([c.to(device) for c in self.pending[w]]).sum(0) for w in widths]).tolist()
        for width, (committed, rows) in zip(widths, totals):
            self.committed[width] = self.committed.get(width, 0.0) + float(committed)
            self.fed_rows[width] = self.fed_rows.get(width, 0.0) + float(rows)
        self.pending.clear()


class CallTimes:
    """What whole calls took at this batch size: decoding seconds per committed row-token per width.

    The pass-cost table times the forward alone; a pass also pays the loop around it (input
    preparation, logits, acceptance, the cache's bookkeeping). Row-by-row calls tell that overhead per
    pass (their decoding time minus the table's forwards); calls of transformers' own one-token loop
    give the reference, their prefill taken off with the prefill the row-by-row calls measured.
    """

    def __init__(self, keep: int = 5) -> None:
        self.keep = keep
        self.samples: dict[int, list[float]] = {}
        self.overheads: list[float] = []
        self.prefills: list[float] = []
        self.greedy_seen = False

    def _add(self, values: list[float], value: float) -> None:
        values.append(value)
        del values[: -self.keep]

    def observe_rows(
        self, width: int, decode_s: float, prefill_s: float, row_tokens: int, passes: int, forward_s: float
    ) -> None:
        """A row-by-row call whose first block fed ``width``: ``forward_s`` is the table's time for its passes."""
        self._add(self.samples.setdefault(width, []), decode_s / max(1, row_tokens))
        self._add(self.prefills, prefill_s)
        if passes:
            self._add(self.overheads, max(0.0, (decode_s - forward_s) / passes))

    def observe_greedy(self, seconds: float, row_tokens: int) -> None:
        """A call of transformers' one-token loop (its prefill included). The first at a batch size is not timed:
        it may compile the loop's forward (``compile=True``) or allocate its cache, and a width timed too slow
        would never be tried, so never timed, again."""
        if not self.greedy_seen:
            self.greedy_seen = True
            return
        prefill = statistics.median(self.prefills) if self.prefills else 0.0
        self._add(self.samples.setdefault(1, []), max(0.0, seconds - prefill) / max(1, row_tokens))

    def get(self, width: int) -> float | None:
        values = self.samples.get(width)
        return statistics.median(values) if values else None

    def overhead(self) -> float | None:
        """Seconds a row-by-row pass spends outside the forward (None before a row-by-row call was timed)."""
        return statistics.median(self.overheads) if self.overheads else None


class WidthPolicy:
    """Chooses a block's window width (``cap``) and learns from what its passes committed (``observe``).

    The width is chosen at a block's first pass and kept for the block: the one of least expected
    seconds per committed token, ``(cost(rows * w) + overhead) / (rows * rate(w))``, after each width
    has been tried on ``explore`` row-passes (exploring costs speed, never exactness). Before any call
    at this batch size was timed the overhead is unknown and a window wider than one token must beat
    one token per pass by ``margin``; once one was, the next call runs one token per pass
    (transformers' loop: AR's own cost) to time that too. From then on timed widths count with their
    timings, the others with the table plus the measured overhead per pass.
    """

    def __init__(
        self,
        cost: PassCost,
        rates: CommitRates,
        widths: Sequence[int],
        times: CallTimes | None = None,
        explore: int = 8,
        margin: float = 0.1,
    ) -> None:
        self.cost = cost
        self.rates = rates
        self.widths = list(widths)
        self.times = times if times is not None else CallTimes()
        self.explore = explore
        self.margin = margin
        self.chosen: list[int] = []
        self.current = self.widths[-1]
        self.measured_now = False

    def best(self, rows: int, most: int) -> int:
        candidates = sorted({*(w for w in self.widths if w < most), most}, reverse=True)
        untried = [w for w in candidates if self.rates.seen(w) < self.explore]
        if untried:
            return untried[0]
        overhead = self.times.overhead()
        table = {w: (self.cost(rows * w) + (overhead or 0.0)) / (rows * self.rates.rate(w)) for w in candidates}
        timed = {w: t for w in candidates if (t := self.times.get(w)) is not None}
        if overhead is None:
            return min(candidates, key=lambda w: table[w] * (1.0 if w == 1 else 1.0 + self.margin))
        if 1 not in timed:
            return 1  # the reference: what one token per pass costs here
        return min(candidates, key=lambda w: timed.get(w, table[w]))

    def forward_seconds(self, passes: int, tokens_fed: int) -> float:
        """The table's time for ``passes`` passes that fed ``tokens_fed`` tokens in all."""
        return passes * self.cost(max(1, round(tokens_fed / max(1, passes)))) if passes else 0.0

    def cap(self, open_: torch.LongTensor, pass_index: int, widest: int | None = None) -> torch.LongTensor:
        """Tokens to feed each row this pass: its open positions, at most the block's width (``widest``:
        ``open_.max()`` when the caller has read it already)."""
        if pass_index == 0:
            self.current = self.best(len(open_), int(open_.max()) if widest is None else widest)
        self.chosen.append(self.current)
        return open_.clamp(max=self.current)

    def observe(self, pass_index: int, fed: torch.LongTensor, accepted: torch.LongTensor) -> None:
        self.rates.observe(self.current, fed, accepted)


def measured_costs(model: Any) -> list[dict[str, Any]]:
    """The pass-cost tables ``"auto"`` measured on ``model``: batch size, device, dtype, path, horizon, table."""
    kept = _POLICIES.get(model, {"costs": {}})
    return [
        {"rows": key[0], "device": key[1], "dtype": key[2], "path": key[3], "horizon": horizon, **cost.to_dict()}
        for (key, horizon), cost in kept["costs"].items()
    ]


def _kept(model: Any) -> dict[str, Any]:
    return _POLICIES.setdefault(model, {"rates": CommitRates(), "costs": {}, "times": {}})


def known_policy(model: Any, key: Any, horizon: int, widths: Sequence[int] | None = None) -> WidthPolicy | None:
    """The model's policy for ``key`` if its pass cost was measured already (None: not yet); ``widths``:
    the widths it may feed (default :func:`candidate_widths`; the compiled path has its fixed ones)."""
    kept = _POLICIES.get(model)
    cost = None if kept is None else kept["costs"].get((key, horizon))
    if cost is None:
        return None
    times = kept["times"].setdefault((key, horizon), CallTimes())
    return WidthPolicy(cost, kept["rates"], candidate_widths(horizon) if widths is None else sorted(widths), times)


def width_policy(
    model: Any,
    key: Any,
    horizon: int,
    measure: Callable[[Sequence[int]], PassCost],
    widths: Sequence[int] | None = None,
) -> WidthPolicy:
    """The model's policy for ``key`` (batch size, dtype, device, path): its pass cost is measured on first use."""
    kept = _kept(model)
    fresh = (key, horizon) not in kept["costs"]
    widths = candidate_widths(horizon) if widths is None else sorted(widths)
    if fresh:
        kept["costs"][(key, horizon)] = measure(widths)
    policy = cast(WidthPolicy, known_policy(model, key, horizon, widths))
    policy.measured_now = fresh  # a call that measured the table is not timed: it paid for the measuring
    return policy
