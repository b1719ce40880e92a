"""Timing error of a replay against its schedule."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

#: Drift is reported only over a playback span of at least this many seconds: it is a
#: slope, and over a short span the send jitter alone makes it arbitrarily large (a
#: 0.025 s replay with 20 us of jitter reads as a million us/min).
MIN_DRIFT_SPAN_S = 10.0


@dataclass(frozen=True)
class TimingReport:
    """How closely frames were sent to their scheduled instants.

    Errors are ``send instant - deadline`` in seconds; ``drift`` is the slope of
    the error over the run (least-squares line, seconds of error per second of
    playback), so a schedule that slowly falls behind shows a positive drift.
    ``drift`` is ``None`` when the run spans less than :data:`MIN_DRIFT_SPAN_S`.
    ``skipped_fd`` counts CAN FD frames left out because the bus is classic CAN.
    """

    frames: int
    span: float
    p50_abs: float
    p99_abs: float
    max_abs: float
    mean: float
    drift: float | None
    completed: bool = True
    skipped_fd: int = 0

    @classmethod
    def from_samples(
        cls,
        offsets: Sequence[float],
        errors: Sequence[float],
        completed: bool = True,
        skipped_fd: int = 0,
    ) -> TimingReport:
        """Summarise per-frame ``errors`` measured at schedule ``offsets``."""
        err = np.asarray(errors, dtype=float)
        t = np.asarray(offsets, dtype=float)
        if err.size == 0:
            return cls(0, 0.0, 0.0, 0.0, 0.0, 0.0, None, completed, skipped_fd)
        abs_err = np.abs(err)
        span = float(t[-1] - t[0])
        drift = float(np.polyfit(t - t[0], err, 1)[0]) if span >= MIN_DRIFT_SPAN_S else None
        return cls(
            frames=int(err.size),
            span=span,
            p50_abs=float(np.percentile(abs_err, 50)),
            p99_abs=float(np.percentile(abs_err, 99)),
            max_abs=float(abs_err.max()),
            mean=float(err.mean()),
            drift=drift,
            completed=completed,
            skipped_fd=skipped_fd,
        )

    def as_dict(self) -> dict[str, float | int | bool | None]:
        return asdict(self)

    def summary(self) -> str:
        """One line for the log: counts, error percentiles, drift and skipped FD frames."""
        state = "replayed" if self.completed else "stopped after"
        drift = (
            f"drift {self.drift * 60e6:+.2f} us/min"
            if self.drift is not None
            else f"drift not measured (needs a span of {MIN_DRIFT_SPAN_S:g} s or more)"
        )
        skipped = (
            f"; skipped {self.skipped_fd} CAN FD frames (the bus is classic CAN; open it with --fd)"
            if self.skipped_fd
            else ""
        )
        return (
            f"{state} {self.frames} frames over {self.span:.3f} s: timing error "
            f"p50 {self.p50_abs * 1e6:.0f} us, p99 {self.p99_abs * 1e6:.0f} us, "
            f"max {self.max_abs * 1e6:.0f} us, mean {self.mean * 1e6:+.0f} us, {drift}{skipped}"
        )
