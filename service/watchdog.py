"""Input freshness and loop-health checks for the daemon's tick. Pure.

A stream is fresh while its newest accepted sample arrived less than `timeout_s` ago
(arrival on the daemon's monotonic clock, so clock offsets between hosts do not matter).
It has recovered once it has been fresh without a gap for `recovery_s`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Freshness:
    last_rx: float = -math.inf  # monotonic arrival time of the newest accepted sample
    fresh_since: float = math.inf  # start of the current unbroken fresh run

    def received(self, t_rx: float, timeout_s: float) -> "Freshness":
        """A sample accepted at t_rx."""
        gap = t_rx - self.last_rx > timeout_s
        return Freshness(t_rx, t_rx if gap or self.fresh_since == math.inf else self.fresh_since)

    def fresh(self, now: float, timeout_s: float) -> bool:
        return now - self.last_rx <= timeout_s

    def fresh_for(self, now: float, timeout_s: float) -> float:
        """How long the stream has been fresh without a gap (0 if it is stale now)."""
        return now - self.fresh_since if self.fresh(now, timeout_s) and self.fresh_since <= now else 0.0

    def age(self, now: float) -> float:
        return now - self.last_rx


@dataclass(frozen=True)
class OverrunMonitor:
    """Counts deadline overruns; `limit` consecutive ones make a fault."""

    total: int = 0
    run: int = 0

    def tick(self, overrun: bool) -> "OverrunMonitor":
        return OverrunMonitor(self.total + 1, self.run + 1) if overrun else OverrunMonitor(self.total, 0)

    def fault(self, limit: int) -> bool:
        return self.run >= limit


@dataclass(frozen=True)
class RateWindow:
    """A stream's arrival rate: samples counted in `n` buckets of `bucket_s`, the rate over
    the last n complete ones. None until the stream has been counted for a whole window.

    Counting over a window (rather than averaging intervals) keeps one scheduling stall of
    a few tens of ms from reading as a slow stream, while a real drop in rate is seen
    within one window.
    """

    bucket_s: float
    n: int = 8
    index: int = 0  # bucket of counts[-1] (the current, incomplete one)
    first: int | None = None  # bucket of the first sample
    counts: tuple[int, ...] = ()

    @staticmethod
    def over(window_s: float, n: int = 8) -> "RateWindow":
        return RateWindow(window_s / n, n, 0, None, (0,) * (n + 1))

    def _at(self, i: int) -> tuple[int, ...]:
        k = i - self.index
        if k <= 0:
            return self.counts
        if k > self.n:
            return (0,) * (self.n + 1)
        return self.counts[k:] + (0,) * k

    def received(self, t_rx: float) -> "RateWindow":
        i = math.floor(t_rx / self.bucket_s)
        c = self._at(i)
        return RateWindow(self.bucket_s, self.n, max(i, self.index), i if self.first is None else self.first,
                          c[:-1] + (c[-1] + 1,))

    def rate(self, now: float) -> float | None:
        i = math.floor(now / self.bucket_s)
        if self.first is None or i - self.first < self.n:
            return None
        return sum(self._at(i)[:-1]) / (self.n * self.bucket_s)
