"""Periodic loops on the monotonic clock, and what their timing looked like."""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable

import numpy as np

# Periods kept for the timing report (the last ten thousand: minutes of a 200 Hz loop).
HISTORY = 10_000


class LoopTimer:
    """Wakes a loop every `period_s` on the absolute schedule t0 + k period (no drift); a late loop
    skips the periods it missed instead of bursting to catch up."""

    def __init__(self, period_s: float, clock: Callable[[], float]) -> None:
        self.period_s = period_s
        self.clock = clock
        self._next: float | None = None
        self._last: float | None = None
        self.periods_s: list[float] = []
        self.overruns = 0

    async def wait(self) -> None:
        now = self.clock()
        if self._next is None:
            self._next = now
        delay = self._next - now
        if delay > 0.0:
            await asyncio.sleep(delay)
        else:
            await asyncio.sleep(0)  # always yield, even when late
        now = self.clock()
        if self._last is not None:
            self.periods_s.append(now - self._last)
            if len(self.periods_s) > HISTORY:
                del self.periods_s[: len(self.periods_s) - HISTORY]
        self._last = now
        missed = max(0, math.floor((now - self._next) / self.period_s))
        self.overruns += missed
        self._next += (missed + 1) * self.period_s

    def summary(self) -> dict[str, float]:
        return {**loop_summary(self.periods_s, self.period_s), "overruns": float(self.overruns)}


def loop_summary(periods_s: list[float], period_s: float) -> dict[str, float]:
    """Achieved rate, mean period, p99 jitter (|period - nominal|) and the longest period of a loop."""
    if not periods_s:
        return {}
    p = np.asarray(periods_s)
    jitter = np.abs(p - period_s)
    return {
        "rate_hz": float(1.0 / p.mean()),
        "period_mean_ms": float(1e3 * p.mean()),
        "jitter_p99_ms": float(1e3 * np.percentile(jitter, 99)),
        "period_max_ms": float(1e3 * p.max()),
    }
