"""Zero-phase low-pass filtering, as the paper applied at 10 Hz before training and validation."""

from __future__ import annotations

import numpy as np
from scipy import signal

from rig.errors import ConfigError

PAPER_CUTOFF_HZ = 10.0


def lowpass(x: np.ndarray, dt: float, cutoff_hz: float = PAPER_CUTOFF_HZ, order: int = 4) -> np.ndarray:
    """Butterworth low-pass run forwards and backwards (``sosfiltfilt``) along axis 0."""
    fs = 1.0 / dt
    if not 0.0 < cutoff_hz < fs / 2:
        raise ConfigError(f"low-pass cut-off {cutoff_hz} Hz must lie in (0, {fs / 2:g}) Hz for a {dt} s sample time")
    x = np.asarray(x, dtype=float)
    sos = signal.butter(order, cutoff_hz, btype="low", fs=fs, output="sos")
    padlen = min(3 * (2 * len(sos) + 1), len(x) - 1)
    return signal.sosfiltfilt(sos, x, axis=0, padlen=padlen)
