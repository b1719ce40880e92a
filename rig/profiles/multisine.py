"""Band-limited multisines: the paper's random-phase sum of sines and a low-crest-factor variant.

Frequencies sit on the record's FFT bins (multiples of ``1 / duration``), so
every multisine is exactly periodic over its record and synthesised with one
inverse FFT.  The low-crest variant keeps the random magnitudes and replaces
the phases: Schroeder phases as a start, then iterative peak clipping with
re-imposed magnitudes (Van der Ouderaa et al., 1988), keeping the best.
"""

from __future__ import annotations

import numpy as np

from rig.errors import ProfileError
from rig.vocab import STEP_S

#: Magnitudes are drawn uniformly from this interval (relative units).
MAGNITUDE_RANGE = (0.1, 1.0)
CREST_ITERATIONS = 200


def frequency_bins(n: int, n_sines: int, band: tuple[float, float], spacing: str) -> np.ndarray:
    """Distinct FFT bin indices of ``n_sines`` frequencies inside ``band`` (Hz).

    ``spacing`` is ``log`` (equal count per decade, the default) or ``linear``
    (consecutive harmonics of one base frequency, which allows the lowest
    crest factors).
    """
    duration = n * STEP_S
    k_lo = max(1, int(np.ceil(band[0] * duration - 1e-9)))
    k_hi = min(n // 2 - 1, int(np.floor(band[1] * duration + 1e-9)))
    if k_hi - k_lo + 1 < n_sines:
        raise ProfileError(
            f"multisine: {n_sines} sines do not fit in {band[0]:g}-{band[1]:g} Hz at "
            f"{duration:g} s (frequency step {1 / duration:g} Hz); lengthen the duration, "
            f"widen the band or use fewer sines"
        )
    if spacing == "linear":
        return harmonic_bins(k_lo, k_hi, n_sines, band, duration)
    if n_sines == 1:
        return np.array([k_hi])
    k = np.rint(np.geomspace(k_lo, k_hi, n_sines)).astype(int)
    for i in range(1, n_sines):  # make the bins distinct, keeping them inside the band
        k[i] = max(k[i], k[i - 1] + 1)
    k[-1] = min(k[-1], k_hi)
    for i in range(n_sines - 2, -1, -1):
        k[i] = min(k[i], k[i + 1] - 1)
    return k


def harmonic_bins(
    k_lo: int, k_hi: int, n_sines: int, band: tuple[float, float], duration: float
) -> np.ndarray:
    """Consecutive harmonics ``j f0 .. (j + n - 1) f0`` of the widest base ``f0`` in the band."""
    for k0 in range(k_hi // n_sines, 0, -1):
        j0 = max(1, -(-k_lo // k0))
        if k0 * (j0 + n_sines - 1) <= k_hi:
            return k0 * np.arange(j0, j0 + n_sines)
    raise ProfileError(
        f"multisine: {n_sines} harmonics do not fit in {band[0]:g}-{band[1]:g} Hz at {duration:g} s"
    )


def synthesise(n: int, bins: np.ndarray, magnitudes: np.ndarray, phases: np.ndarray) -> np.ndarray:
    """``sum(m cos(2 pi k t / T + phi))`` on ``n`` samples."""
    spectrum = np.zeros(n // 2 + 1, dtype=complex)
    spectrum[bins] = 0.5 * n * magnitudes * np.exp(1j * phases)
    return np.fft.irfft(spectrum, n)


def crest_factor(x: np.ndarray) -> float:
    """Peak over RMS of ``x`` about its mean."""
    x = x - x.mean()
    return float(np.max(np.abs(x)) / np.sqrt(np.mean(x * x)))


def schroeder_phases(magnitudes: np.ndarray) -> np.ndarray:
    """Schroeder's (1970) phases for the given magnitudes (low crest for flat spectra)."""
    power = magnitudes**2 / np.sum(magnitudes**2)
    i = np.arange(len(magnitudes))
    return -2 * np.pi * np.array([np.sum((k - i[:k]) * power[:k]) for k in i])


def low_crest_phases(n: int, bins: np.ndarray, magnitudes: np.ndarray) -> np.ndarray:
    """Phases that lower the crest factor of a multisine with fixed magnitudes."""
    phases = schroeder_phases(magnitudes)
    best_phases, best_crest = phases, crest_factor(synthesise(n, bins, magnitudes, phases))
    for _ in range(CREST_ITERATIONS):
        x = synthesise(n, bins, magnitudes, phases)
        peak = np.max(np.abs(x))
        x = np.clip(x, -0.8 * peak, 0.8 * peak)
        phases = np.angle(np.fft.rfft(x)[bins])
        crest = crest_factor(synthesise(n, bins, magnitudes, phases))
        if crest < best_crest:
            best_phases, best_crest = phases, crest
    return best_phases


def multisine(
    n: int,
    rng: np.random.Generator,
    n_sines: int,
    band: tuple[float, float],
    spacing: str,
    crest: str,
) -> tuple[np.ndarray, float]:
    """A zero-mean multisine of ``n`` samples scaled to span -1..1, and its crest factor.

    Magnitudes are random (uniform in :data:`MAGNITUDE_RANGE`); phases are
    random (``crest="random"``, the paper's) or optimised (``crest="low"``).
    """
    bins = frequency_bins(n, n_sines, band, spacing)
    magnitudes = rng.uniform(*MAGNITUDE_RANGE, size=n_sines)
    phases = rng.uniform(0.0, 2 * np.pi, size=n_sines)
    if crest == "low":
        phases = low_crest_phases(n, bins, magnitudes)
    x = synthesise(n, bins, magnitudes, phases)
    lo, hi = x.min(), x.max()
    return 2 * (x - lo) / (hi - lo) - 1, crest_factor(x)
