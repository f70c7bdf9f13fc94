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
import time
import weakref
from collections.abc import Callable, Sequence
from typing import Any

import torch

__all__ = ["CommitRates", "PassCost", "WidthPolicy", "candidate_widths", "known_policy", "width_policy"]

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

    def rate(self, width: int) -> float:
        prior_tokens, prior_rows = max(1.0, width / 2), 1.0
        return (self.committed.get(width, 0.0) + prior_tokens) / (self.fed_rows.get(width, 0.0) + prior_rows)

    def seen(self, width: int) -> float:
        """Row-passes observed at ``width`` (one token per pass always commits one: nothing to learn)."""
        return float("inf") if width == 1 else self.fed_rows.get(width, 0.0)

    def observe(self, width: int, fed: torch.LongTensor, accepted: torch.LongTensor) -> None:
        """A pass capped at ``width`` fed ``fed[b]`` tokens to row b, which committed ``accepted[b]``."""
        fed_rows = fed > 0
        self.committed[width] = self.committed.get(width, 0.0) + float(accepted[fed_rows].sum())
        self.fed_rows[width] = self.fed_rows.get(width, 0.0) + float(fed_rows.sum())


class WidthPolicy:
    """Chooses a block's window width (``cap``) and learns from what its passes committed (``observe``).

    The width is chosen at a block's first pass and kept for the block: the one of least expected
    seconds per committed token, ``cost(rows * w) / (rows * rate(w))``, after each candidate has been
    tried on ``explore`` row-passes (exploring costs speed, never exactness). A window wider than one
    token must beat one token per pass by ``margin``: the measured cost is the forward alone, and a
    multi-token pass also pays the loop's bookkeeping, which one token per pass (the AR loop) does not.
    """

    def __init__(
        self, cost: PassCost, rates: CommitRates, widths: Sequence[int], explore: int = 8, margin: float = 0.1
    ) -> None:
        self.cost = cost
        self.rates = rates
        self.widths = list(widths)
        self.explore = explore
        self.margin = margin
        self.chosen: list[int] = []
        self.current = self.widths[-1]

    def best(self, rows: int, most: int) -> int:
        candidates = sorted({*(w for w in self.widths if w < most), most}, reverse=True)
        untried = [w for w in candidates if self.rates.seen(w) < self.explore]
        if untried:
            return untried[0]

        def per_token(w: int) -> float:
            return self.cost(rows * w) / (rows * self.rates.rate(w)) * (1.0 if w == 1 else 1.0 + self.margin)

        return min(candidates, key=per_token)

    def cap(self, open_: torch.LongTensor, pass_index: int) -> torch.LongTensor:
        """Tokens to feed each row this pass: its open positions, at most the block's width."""
        if pass_index == 0:
            self.current = self.best(len(open_), int(open_.max()))
        self.chosen.append(self.current)
        return open_.clamp(max=self.current)

    def observe(self, pass_index: int, fed: torch.LongTensor, accepted: torch.LongTensor) -> None:
        self.rates.observe(self.current, fed, accepted)


def known_policy(model: Any, key: Any, horizon: int) -> WidthPolicy | None:
    """The model's policy for ``key`` if its pass cost was measured already (None: not yet)."""
    kept = _POLICIES.get(model)
    cost = None if kept is None else kept["costs"].get((key, horizon))
    return None if cost is None else WidthPolicy(cost, kept["rates"], candidate_widths(horizon))


def width_policy(model: Any, key: Any, horizon: int, measure: Callable[[Sequence[int]], PassCost]) -> WidthPolicy:
    """The model's policy for ``key`` (batch size, dtype, device): its pass cost is measured on first use."""
    kept = _POLICIES.setdefault(model, {"rates": CommitRates(), "costs": {}})
    widths = candidate_widths(horizon)
    cost = kept["costs"].get((key, horizon))
    if cost is None:
        cost = kept["costs"][(key, horizon)] = measure(widths)
    return WidthPolicy(cost, kept["rates"], widths)
