"""Timing error of a replay against its schedule."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class TimingReport:
    """How closely frames were sent to their scheduled instants.

    Errors are ``send instant - deadline`` in seconds; ``drift`` is the slope of
    the error over the run (least-squares line, seconds of error per second of
    playback), so a schedule that slowly falls behind shows a positive drift.
    """

    frames: int
    span: float
    p50_abs: float
    p99_abs: float
    max_abs: float
    mean: float
    drift: float
    completed: bool = True

    @classmethod
    def from_samples(
        cls, offsets: Sequence[float], errors: Sequence[float], completed: bool = True
    ) -> TimingReport:
        """Summarise per-frame ``errors`` measured at schedule ``offsets``."""
        err = np.asarray(errors, dtype=float)
        t = np.asarray(offsets, dtype=float)
        if err.size == 0:
            return cls(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, completed)
        abs_err = np.abs(err)
        span = float(t[-1] - t[0])
        drift = float(np.polyfit(t - t[0], err, 1)[0]) if err.size > 1 and span > 0 else 0.0
        return cls(
            frames=int(err.size),
            span=span,
            p50_abs=float(np.percentile(abs_err, 50)),
            p99_abs=float(np.percentile(abs_err, 99)),
            max_abs=float(abs_err.max()),
            mean=float(err.mean()),
            drift=drift,
            completed=completed,
        )

    def as_dict(self) -> dict[str, float | int | bool]:
        return asdict(self)

    def summary(self) -> str:
        """One line for the log: counts, error percentiles and drift."""
        state = "replayed" if self.completed else "stopped after"
        return (
            f"{state} {self.frames} frames over {self.span:.3f} s: timing error "
            f"p50 {self.p50_abs * 1e6:.0f} us, p99 {self.p99_abs * 1e6:.0f} us, "
            f"max {self.max_abs * 1e6:.0f} us, mean {self.mean * 1e6:+.0f} us, "
            f"drift {self.drift * 60e6:+.2f} us/min"
        )
