"""Counters and latency percentiles of a running observer."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np


class LatencyWindow:
    """The most recent ``capacity`` latencies (seconds) in a ring buffer."""

    def __init__(self, capacity: int = 65536) -> None:
        self._buf = np.zeros(capacity)
        self._next = 0
        self.count = 0
        self.max = 0.0

    def record(self, latency: float) -> None:
        buf = self._buf
        buf[self._next] = latency
        self._next = (self._next + 1) % buf.size
        self.count += 1
        if latency > self.max:
            self.max = latency

    def recent(self, n: int | None = None) -> np.ndarray:
        """The last ``n`` samples (all that are held if ``None``), oldest first."""
        held = min(self.count, self._buf.size)
        n = held if n is None else min(n, held)
        end = self._next
        idx = np.arange(end - n, end) % self._buf.size
        return self._buf[idx]

    def percentiles(self, n: int | None = None) -> tuple[float, float]:
        """``(p50, p99)`` of the last ``n`` samples, ``(0, 0)`` when there are none."""
        samples = self.recent(n)
        if samples.size == 0:
            return 0.0, 0.0
        p50, p99 = np.percentile(samples, [50, 99])
        return float(p50), float(p99)


@dataclass
class ObserverStats:
    """What the observer has seen since it started.

    ``processed`` counts accepted input frames (commands and pressures),
    ``rejected`` failed input frames by reason (``crc``, ``counter``, ``dlc``,
    ``range``, ``unknown``), ``gaps`` missing-step events, ``stale`` command
    timeouts, ``late`` pressure frames held back on the way (realtime), ``errors``
    exceptions caught while handling a frame.
    """

    processed: int = 0
    rejected: Counter = field(default_factory=Counter)
    gaps: int = 0
    stale: int = 0
    late: int = 0
    counter_skips: int = 0
    errors: int = 0
    estimates: int = 0
    latency: LatencyWindow = field(default_factory=LatencyWindow)

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    @property
    def out_of_order(self) -> int:
        """``TCU_Pressure`` steps not paired in order: gaps, stale commands and late frames
        (``OBS_Status.Gaps``)."""
        return self.gaps + self.stale + self.late

    def as_dict(self) -> dict[str, object]:
        """The counts and latency figures (microseconds) as a JSON-serialisable dict."""
        p50, p99 = self.latency.percentiles()
        return {
            "processed": self.processed,
            "rejected": dict(sorted(self.rejected.items())),
            "rejected_total": self.rejected_total,
            "estimates": self.estimates,
            "gaps": self.gaps,
            "stale": self.stale,
            "late": self.late,
            "counter_skips": self.counter_skips,
            "errors": self.errors,
            "latency_count": self.latency.count,
            "latency_p50_us": p50 * 1e6,
            "latency_p99_us": p99 * 1e6,
            "latency_max_us": self.latency.max * 1e6,
        }

    def summary(self) -> str:
        p50, p99 = self.latency.percentiles()
        reasons = ", ".join(f"{k} {v}" for k, v in sorted(self.rejected.items())) or "none"
        text = (
            f"frames processed {self.processed}, rejected {self.rejected_total} ({reasons}), "
            f"estimates {self.estimates}, gaps {self.gaps}, stale commands {self.stale}, "
            f"late frames {self.late}, counter skips {self.counter_skips}, "
            f"handler errors {self.errors}"
        )
        if self.latency.count:
            text += (
                f"; latency p50 {p50 * 1e6:.0f} us, p99 {p99 * 1e6:.0f} us, "
                f"max {self.latency.max * 1e6:.0f} us over {self.latency.count} frames"
            )
        return text
