"""Pressure references (bar) on the 10 ms grid: const, step, ramp, csv, and shift presets.

A :class:`Reference` is the clutch-pressure request per step plus its *phases*
(name, first step, end step), which the metrics use: a fill hold, a torque-phase
ramp, a hold, a release. The generic shapes come from :mod:`rig.profiles` (its
waveforms, time grid and CSV resampling); the shift presets are built from
segments here.

Shift presets (the default unit: an open clutch sits at -1.5 bar effective, the
piston strokes at about 0.5-1.5 bar, near 58-64 % SOL, and engages beyond):

- ``upshift``: open; a fast fill pulse to 3 bar for 60 ms; a fill hold at 1 bar
  (near the kiss point); a torque-phase ramp to the target (4.5 bar) over 0.4 s; a
  hold; a release ramp to open over 0.2 s.
- ``downshift``: the off-going clutch from its hold (4.5 bar): a step down to the
  slip level (2.5 bar), a release ramp to the kiss point over 0.4 s, then open.
- ``shifts``: up- and down-shifts in turn with targets 3.5, 4.5 and 4 bar, repeated to
  the duration (default 10 s).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rig.errors import ProfileError
from rig.profiles import shapes
from rig.profiles.csvfile import read_columns, resample, span_samples
from rig.profiles.profile import n_samples, time_grid
from rig.vocab import STEP_S

#: The pressure of an open clutch (bar, effective: engaging minus balance side).
OPEN_BAR = -1.5
#: Fill hold level near the kiss point (bar).
KISS_BAR = 1.0
#: Requests outside this range are refused (bar): the model's trained output range.
REFERENCE_RANGE = (-2.0, 7.0)
#: Columns of a reference CSV.
CSV_COLUMNS = ("t", "p_ref")

TYPES = ("const", "step", "ramp", "csv")
#: Seed of :func:`tuning_reference`, the controllers' tuning set.
TUNING_SEED = 1212
PRESETS = ("upshift", "downshift", "shifts")


@dataclass
class Reference:
    """``p_ref`` (bar) per 10 ms step, its ``phases`` ``(name, start, end)`` and its ``meta``."""

    p_ref: np.ndarray
    name: str
    phases: list[tuple[str, int, int]] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        lo, hi = REFERENCE_RANGE
        if len(self.p_ref) < 2:
            raise ProfileError(f"reference {self.name!r}: needs at least 2 steps")
        if not np.all(np.isfinite(self.p_ref)) or self.p_ref.min() < lo or self.p_ref.max() > hi:
            raise ProfileError(f"reference {self.name!r}: requests must lie in {lo:g}..{hi:g} bar")

    def __len__(self) -> int:
        return len(self.p_ref)

    @property
    def t(self) -> np.ndarray:
        return np.arange(len(self.p_ref)) * STEP_S

    def preview(self, k: int, steps: int) -> np.ndarray:
        """Requests for steps k .. k + steps - 1, the last one held past the end."""
        idx = np.minimum(np.arange(k, k + steps), len(self.p_ref) - 1)
        return self.p_ref[idx]


class _Segments:
    """Builds a reference from held levels and ramps, recording the phases."""

    def __init__(self, start: float) -> None:
        self.values: list[np.ndarray] = []
        self.phases: list[tuple[str, int, int]] = []
        self.level = start
        self.length = 0

    def hold(self, name: str, level: float, seconds: float) -> None:
        n = round(seconds / STEP_S)
        self._add(name, np.full(n, level))
        self.level = level

    def ramp(self, name: str, level: float, seconds: float) -> None:
        n = round(seconds / STEP_S)
        self._add(name, np.linspace(self.level, level, n + 1)[1:])
        self.level = level

    def _add(self, name: str, values: np.ndarray) -> None:
        self.values.append(values)
        self.phases.append((name, self.length, self.length + len(values)))
        self.length += len(values)

    def upshift(
        self,
        target: float,
        pulse: float = 3.0,
        pulse_s: float = 0.06,
        kiss: float = KISS_BAR,
        fill_s: float = 0.3,
        ramp_s: float = 0.4,
        hold_s: float = 0.8,
        release_s: float = 0.2,
    ) -> None:
        self.hold("open", OPEN_BAR, 0.3)
        self.hold("fill-pulse", pulse, pulse_s)
        self.hold("fill-hold", kiss, fill_s)
        self.ramp("torque-ramp", target, ramp_s)
        self.hold("hold", target, hold_s)
        self.ramp("release", OPEN_BAR, release_s)
        self.hold("open", OPEN_BAR, 0.3)

    def downshift(
        self,
        target: float,
        apply_s: float = 0.3,
        hold_s: float = 0.5,
        slip: float = 2.0,
        slip_s: float = 0.4,
        release_s: float = 0.4,
        kiss: float = KISS_BAR,
    ) -> None:
        self.hold("open", OPEN_BAR, 0.2)
        self.ramp("apply", target, apply_s)
        self.hold("hold", target, hold_s)
        self.hold("slip", target - slip, slip_s)
        self.ramp("release", kiss, release_s)
        self.hold("release-hold", kiss, 0.2)
        self.hold("open", OPEN_BAR, 0.4)

    def array(self) -> np.ndarray:
        return np.concatenate(self.values)


def _shift_preset(name: str, duration: float | None, target: float | None) -> Reference:
    seg = _Segments(OPEN_BAR)
    if name == "upshift":
        seg.upshift(4.5 if target is None else target)
    elif name == "downshift":
        seg.downshift(4.5 if target is None else target)
    else:
        steps = n_samples(10.0 if duration is None else duration)
        targets = (3.5, 4.5, 4.0) if target is None else (target,)
        i = 0
        while seg.length < steps:
            level = targets[i % len(targets)]
            if i % 2 == 0:
                seg.upshift(level)
            else:
                seg.downshift(level)
            i += 1
        p = seg.array()[:steps]
        phases = [(n, s, min(e, steps)) for n, s, e in seg.phases if s < steps]
        return Reference(p, name, phases, {"type": "preset", "preset": name})
    p = seg.array()
    if duration is not None:  # pad with the open clutch (or cut) to the duration
        steps = n_samples(duration)
        p = np.concatenate([p, np.full(max(steps - len(p), 0), OPEN_BAR)])[:steps]
    phases = [(n, s, min(e, len(p))) for n, s, e in seg.phases if s < len(p)]
    return Reference(p, name, phases, {"type": "preset", "preset": name})


def tuning_reference(seed: int = TUNING_SEED, duration: float = 30.0) -> Reference:
    """The tuning set: up- and down-shifts of the presets' family, in random order.

    Built from the presets' segments, with every level and duration drawn around the
    presets' (seeded by ``seed``): targets 3-5 bar, fill pulses 2.7-3.3 bar for 50-70 ms,
    kiss levels 0.9-1.1 bar, every phase's duration within +-25 %, slips 1.8-2.2 bar
    below the target. The controllers' tuned constants are selected on it
    (``benchmarks/control_tuning.py``), never on the shift presets, which are the
    evaluation references.
    """
    rng = np.random.default_rng(seed)

    def around(value: float) -> float:
        return float(value * rng.uniform(0.75, 1.25))

    seg = _Segments(OPEN_BAR)
    steps = n_samples(duration)
    while seg.length < steps:
        target = float(rng.uniform(3.0, 5.0))
        kiss = float(rng.uniform(0.9, 1.1))
        if rng.random() < 0.5:
            seg.upshift(
                target,
                pulse=float(rng.uniform(2.7, 3.3)),
                pulse_s=float(rng.choice([0.05, 0.06, 0.07])),
                kiss=kiss,
                fill_s=around(0.3),
                ramp_s=around(0.4),
                hold_s=around(0.8),
                release_s=around(0.2),
            )
        else:
            seg.downshift(
                target,
                apply_s=around(0.3),
                hold_s=around(0.5),
                slip=float(rng.uniform(1.8, 2.2)),
                slip_s=around(0.4),
                release_s=around(0.4),
                kiss=kiss,
            )
    p = seg.array()[:steps]
    phases = [(n, s, min(e, steps)) for n, s, e in seg.phases if s < steps]
    return Reference(p, "tuning", phases, {"type": "tuning", "seed": seed})


def build_reference(
    name: str,
    duration: float | None = None,
    level: float | None = None,
    low: float = OPEN_BAR,
    high: float = 4.0,
    levels: int = 3,
    period: float = 1.0,
    cycles: float = 1.0,
    file: str | Path | None = None,
) -> Reference:
    """The reference type or preset ``name`` (see the module doc); bad input: :class:`ProfileError`.

    ``const``: ``level`` bar; ``step``: a staircase of ``levels`` levels over
    ``low``..``high``, each ``period`` s, up and down; ``ramp``: ``cycles``
    triangles ``low`` -> ``high`` -> ``low``; ``csv``: ``file`` with columns
    ``t,p_ref`` (s, bar), resampled linearly to 10 ms. Presets take ``duration``
    and ``level`` (their target).
    """
    if name in PRESETS:
        return _shift_preset(name, duration, level)
    if name == "csv":
        if file is None:
            raise ProfileError("reference csv needs a file (--file CSV)")
        return read_reference(file)
    meta: dict[str, Any] = {"type": name}
    if name == "const":
        value = 2.0 if level is None else level
        n = n_samples(5.0 if duration is None else duration)
        meta.update(level=value)
        return Reference(np.full(n, float(value)), name, [("hold", 0, n)], meta)
    if name in ("step", "ramp"):
        if not high > low:
            raise ProfileError(f"reference {name}: high ({high:g}) must exceed low ({low:g})")
        if name == "step":
            if levels < 2 or period <= 0:
                raise ProfileError("reference step: needs at least 2 levels and a positive period")
            total = (2 * levels - 1) * period if duration is None else duration
            n = len(time_grid(total))
            unit = shapes.step(n, levels, period, "updown", np.random.default_rng(0))
            per = round(period / STEP_S)
            phases = [("step", s, min(s + per, n)) for s in range(0, n, per)]
        else:
            n = n_samples(10.0 if duration is None else duration)
            unit = shapes.ramp(n, cycles)
            phases = [("ramp", 0, n)]
        meta.update(low=low, high=high, levels=levels, period=period, cycles=cycles)
        return Reference(low + (high - low) * unit, name, phases, meta)
    raise ProfileError(
        f"unknown reference {name!r}; types: {', '.join(TYPES)}; presets: {', '.join(PRESETS)}"
    )


def read_reference(path: str | Path) -> Reference:
    """A reference from CSV: header ``t,p_ref`` (other columns ignored), ``#`` comments skipped.

    Read by the profiles' CSV reader; every problem is one :class:`ProfileError`
    naming the file, line and column.
    """
    path = Path(path)
    lo, hi = REFERENCE_RANGE
    t, p_ref = read_columns(path, CSV_COLUMNS, {"p_ref": (lo, hi, f"{lo:g}..{hi:g} bar")})
    n = span_samples(t)
    values_on_grid = resample(t, p_ref, n, "linear")
    return Reference(values_on_grid, path.stem, [("csv", 0, n)], {"type": "csv", "file": str(path)})
