"""What a verification pass costs by the number of tokens it feeds, measured on the decoder's own passes, and the
draft length that pays for itself.

A draft of ``d`` tokens is worth feeding when the tokens it is expected to confirm per second beat those of a
shorter one. On a GPU a pass costs about the same whatever a few more tokens it feeds (memory-bound), so long
drafts pay even at modest acceptance. On a CPU at real size each fed token costs a sizeable part of a pass
(the linear layers' matmuls grow with the rows fed; ``benchmarks/bench_pass_cost.py --size 0.8B`` measures it,
docs/performance.md has the numbers), so long drafts pay only when they are mostly right.

The costs are kept per model and batch size for the model's lifetime (measured once, then used by every decoder
of that model): the median of each width's recent passes (a pass slowed by another process, or a compiled
width's first call, which includes its compilation, does not move it), and between or beyond the measured
widths a straight line fitted through them (one measured width: a flat line, which tries longer drafts and so
measures them).
"""

from __future__ import annotations

import weakref
from collections import deque
from statistics import median

_RECENT = 9  # passes per width that make its median (the newest ones: the KV length grows within a query)

_SHARED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


class PassCosts:
    """Seconds of a pass by fed width, for one model and batch size, and how often its drafts are right."""

    def __init__(self) -> None:
        self.seconds: dict[int, deque[float]] = {}
        # draft tokens confirmed / rejected (one rejection ends a draft), the older ones fading out
        self.hits, self.misses = 1.0, 1.0

    def observe(self, accepted: int, drafted: int) -> None:
        """One row's verified draft: ``accepted`` of its ``drafted`` tokens kept (a prefix)."""
        if drafted <= 0:
            return
        fade = 0.98**drafted
        self.hits = self.hits * fade + accepted
        self.misses = self.misses * fade + (1 if accepted < drafted else 0)

    @property
    def acceptance(self) -> float:
        """The chance that a draft token is right given that the ones before it were."""
        return self.hits / (self.hits + self.misses)

    @classmethod
    def of(cls, model, batch: int) -> PassCosts:
        """The costs measured for ``model`` at ``batch`` rows (kept as long as the model lives)."""
        per_batch = _SHARED.setdefault(model, {})
        if batch not in per_batch:
            per_batch[batch] = cls()
        return per_batch[batch]

    def record(self, width: int, seconds: float) -> None:
        self.seconds.setdefault(width, deque(maxlen=_RECENT)).append(seconds)

    def estimate(self, width: int) -> float | None:
        """The expected seconds of a pass feeding ``width`` tokens; None before any pass was measured."""
        if width in self.seconds:
            return median(self.seconds[width])
        if not self.seconds:
            return None
        points = [(w, median(s)) for w, s in self.seconds.items()]
        if len(points) == 1:
            return points[0][1]
        n = len(points)
        mean_w = sum(w for w, _ in points) / n
        mean_s = sum(s for _, s in points) / n
        var = sum((w - mean_w) ** 2 for w, _ in points)
        slope = max(sum((w - mean_w) * (s - mean_s) for w, s in points) / var, 0.0)
        return max(mean_s + slope * (width - mean_w), min(s for _, s in points))


def worth_drafting(costs: PassCosts, pending: int, available: int, acceptance: float) -> int:
    """How many of ``available`` draft tokens to feed after ``pending`` tokens that must be fed anyway: the ``d``
    that maximises the expected tokens gained per second, ``(1 + p + p² + … + p^d) / cost(pending + d)`` with
    ``p`` the chance that a draft token is right given the previous ones were. Unmeasured costs: all of them."""
    if available <= 0:
        return 0
    base = costs.estimate(max(pending, 1))
    if base is None:
        return available
    best, best_rate = 0, 1.0 / base
    gained, term = 1.0, 1.0
    for d in range(1, available + 1):
        term *= acceptance
        gained += term
        cost = costs.estimate(pending + d)
        rate = gained / cost if cost else float("inf")
        if rate > best_rate:
            best, best_rate = d, rate
    return best
