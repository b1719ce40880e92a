"""Unit waveforms (0..1) of the generated profile types, on ``n`` samples of the 10 ms grid."""

from __future__ import annotations

import numpy as np

from rig.vocab import STEP_S


def ramp(n: int, cycles: float) -> np.ndarray:
    """Triangle 0 -> 1 -> 0, ``cycles`` times (0.5 ramps up only), with every corner on a sample."""
    segments = round(2 * float(cycles))
    corners = np.rint(np.linspace(0, n - 1, segments + 1))
    return np.interp(np.arange(n), corners, np.arange(segments + 1) % 2)


def step_sequence(levels: int, order: str, holds: int, rng: np.random.Generator) -> np.ndarray:
    """Level fractions held one period each.

    ``order`` is ``updown`` (0 .. 1 .. 0 ..) or ``random`` (no level twice in a row).
    """
    fractions = np.linspace(0.0, 1.0, levels)
    if order == "updown":
        cycle = np.r_[np.arange(levels), np.arange(levels - 2, 0, -1)]
        return fractions[cycle[np.arange(holds) % len(cycle)]]
    index = [int(rng.integers(levels))]
    for _ in range(holds - 1):  # draw among the other levels so every hold is a step
        nxt = int(rng.integers(levels - 1))
        index.append(nxt + (nxt >= index[-1]))
    return fractions[index]


def step(n: int, levels: int, period: float, order: str, rng: np.random.Generator) -> np.ndarray:
    """Staircase of ``levels`` levels, each held ``period`` seconds."""
    per_hold = max(1, round(float(period) / STEP_S))
    holds = -(-n // per_hold)
    return np.repeat(step_sequence(levels, order, holds, rng), per_hold)[:n]


def sine(n: int, freq: float) -> np.ndarray:
    """``0.5 - 0.5 cos(2 pi f t)``: starts at the low end of the range."""
    return 0.5 - 0.5 * np.cos(2 * np.pi * freq * STEP_S * np.arange(n))
