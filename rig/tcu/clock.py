"""Drift-free periodic schedule on the monotonic clock, and step-jitter statistics.

The schedule never sleeps "one period": step ``k`` is due at ``start + k * period``
(absolute deadlines), so a late step does not push the later ones back and the
plant time stays tied to the wall clock.
"""

from __future__ import annotations

import collections
import math
import os
import time
from dataclasses import dataclass

#: Histogram resolution of :class:`JitterStats` (seconds per bin).
JITTER_BIN_S = 10e-6
#: Lateness above this lands in the overflow bin of the histogram.
JITTER_RANGE_S = 0.1


@dataclass(frozen=True)
class JitterSummary:
    """Step lateness against the absolute schedule, in milliseconds."""

    steps: int
    p50_ms: float
    p99_ms: float
    max_ms: float
    overruns: int

    def __str__(self) -> str:
        return (
            f"step jitter p50 {self.p50_ms:.3f} ms, p99 {self.p99_ms:.3f} ms, "
            f"max {self.max_ms:.3f} ms over {self.steps} steps, {self.overruns} overruns"
        )


class JitterStats:
    """Lateness of each step start against its deadline.

    Keeps a fixed-size histogram (10 us bins) for the whole run, so memory does not
    grow with run time, and the last ``window`` samples for a recent p99.
    """

    def __init__(self, period_s: float, window: int = 100) -> None:
        self.period_s = period_s
        self._bins = [0] * (int(JITTER_RANGE_S / JITTER_BIN_S) + 1)
        self._recent: collections.deque[float] = collections.deque(maxlen=window)
        self.steps = 0
        self.max_s = 0.0
        self.overruns = 0

    def add(self, lateness_s: float) -> None:
        lateness_s = max(lateness_s, 0.0)
        self.steps += 1
        self.max_s = max(self.max_s, lateness_s)
        if lateness_s >= self.period_s:
            self.overruns += 1
        self._bins[min(int(lateness_s / JITTER_BIN_S), len(self._bins) - 1)] += 1
        self._recent.append(lateness_s)

    def add_overruns(self, count: int) -> None:
        """Count steps that were skipped because the schedule fell too far behind."""
        self.overruns += count

    def recent_p99_s(self) -> float:
        """p99 lateness over the last ``window`` steps (seconds)."""
        if not self._recent:
            return 0.0
        ordered = sorted(self._recent)
        return ordered[min(len(ordered) - 1, math.ceil(0.99 * len(ordered)) - 1)]

    def quantile_s(self, q: float) -> float:
        """Quantile of the whole run, to the histogram resolution (upper bin edge)."""
        if not self.steps:
            return 0.0
        rank = max(1, math.ceil(q * self.steps))
        seen = 0
        for index, count in enumerate(self._bins):
            seen += count
            if seen >= rank:
                return min((index + 1) * JITTER_BIN_S, self.max_s)
        return self.max_s

    def summary(self) -> JitterSummary:
        return JitterSummary(
            steps=self.steps,
            p50_ms=1e3 * self.quantile_s(0.50),
            p99_ms=1e3 * self.quantile_s(0.99),
            max_ms=1e3 * self.max_s,
            overruns=self.overruns,
        )


class DeadlineSchedule:
    """Absolute deadlines ``start + k * period`` on :func:`time.monotonic`.

    :meth:`wait` sleeps until the next deadline and returns the lateness of the
    wake-up. When the schedule has fallen more than ``max_catch_up`` periods
    behind (the process was stopped or starved), it skips ahead to the current
    period instead of bursting the missed steps, and reports how many it skipped.
    """

    def __init__(self, period_s: float, max_catch_up: int = 5, start: float | None = None) -> None:
        self.period_s = period_s
        self.max_catch_up = max_catch_up
        self.start = time.monotonic() if start is None else start
        self.index = 0

    def deadline(self, index: int | None = None) -> float:
        return self.start + (self.index if index is None else index) * self.period_s

    def wait(self, should_stop=None) -> tuple[float, int]:
        """Sleep until deadline ``index``; return ``(lateness_s, skipped_steps)``.

        ``should_stop`` (a callable) is polled at least every 100 ms so a signal can end
        a long wait.
        """
        deadline = self.deadline()
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            if should_stop is not None and should_stop():
                break
            time.sleep(min(remaining, 0.1))
        now = time.monotonic()
        skipped = 0
        behind = int((now - deadline) / self.period_s)
        if behind > self.max_catch_up:
            skipped = behind
            self.index += behind
            deadline = self.deadline()
        self.index += 1
        return now - deadline, skipped


def use_realtime_priority(priority: int) -> str | None:
    """Switch the calling thread (and threads it starts later) to ``SCHED_FIFO`` at ``priority``.

    Returns ``None`` on success, else why it was not possible (the caller warns and
    carries on with normal scheduling). Needs ``CAP_SYS_NICE`` or an ``rtprio`` limit.
    """
    if not hasattr(os, "sched_setscheduler"):
        return "SCHED_FIFO is not available on this platform"
    low, high = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    if not low <= priority <= high:
        return f"SCHED_FIFO priority must be within {low}..{high}, not {priority}"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        return (
            f"cannot switch to SCHED_FIFO priority {priority}: {exc.strerror} "
            "(needs CAP_SYS_NICE or rtprio)"
        )
    return None
