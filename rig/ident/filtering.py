"""The 10 Hz low-pass of the paper: zero-phase for identification, causal for live data.

The identifier filters recorded data forwards and backwards (``sosfiltfilt``), as
the paper did, which is only possible offline. A model trained on it sees a
smooth, band-limited signal, so live data must go through a low-pass too:
:class:`CausalLowpass` runs the same Butterworth forwards only, one sample at a
time, from coefficients stored in the model file (``prefilter`` header), so the
observer needs neither scipy nor the original data.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from rig.errors import ConfigError

PAPER_CUTOFF_HZ = 10.0
ORDER = 4


def butter_sos(dt: float, cutoff_hz: float = PAPER_CUTOFF_HZ, order: int = ORDER) -> np.ndarray:
    """Second-order sections of the Butterworth low-pass (``scipy.signal.butter``)."""
    from scipy import signal

    fs = 1.0 / dt
    if not 0.0 < cutoff_hz < fs / 2:
        raise ConfigError(
            f"low-pass cut-off {cutoff_hz} Hz must lie in (0, {fs / 2:g}) Hz "
            f"for a {dt} s sample time"
        )
    return signal.butter(order, cutoff_hz, btype="low", fs=fs, output="sos")


def lowpass(
    x: np.ndarray, dt: float, cutoff_hz: float = PAPER_CUTOFF_HZ, order: int = ORDER
) -> np.ndarray:
    """Butterworth low-pass run forwards and backwards (``sosfiltfilt``) along axis 0."""
    from scipy import signal

    sos = butter_sos(dt, cutoff_hz, order)
    x = np.asarray(x, dtype=float)
    padlen = min(3 * (2 * len(sos) + 1), len(x) - 1)
    return signal.sosfiltfilt(sos, x, axis=0, padlen=padlen)


def prefilter_header(dt: float, cutoff_hz: float | None, order: int = ORDER) -> dict | None:
    """The ``prefilter`` entry of a model header: what the training data went through."""
    if not cutoff_hz:
        return None
    sos = butter_sos(dt, cutoff_hz, order)
    return {
        "kind": "butterworth",
        "cutoff_hz": float(cutoff_hz),
        "order": order,
        "zero_phase": True,
        "sos": sos.tolist(),
    }


class CausalLowpass:
    """A cascade of second-order sections run forwards on ``channels`` signals, sample by sample.

    Transposed direct form II, in plain Python floats: about 1 us per channel and
    step, against 37 us for a one-sample ``scipy.signal.sosfilt`` call. The first
    sample after :meth:`reset` starts every section at its steady state for that
    value, so a held signal passes unchanged.
    """

    def __init__(self, sos: Sequence[Sequence[float]], channels: int) -> None:
        sections = [tuple(float(c) for c in row) for row in sos]
        if not sections or any(len(row) != 6 or row[3] == 0.0 for row in sections):
            raise ConfigError(
                "prefilter: 'sos' must be rows of six coefficients (b0 b1 b2 a0 a1 a2), a0 non-zero"
            )
        # Normalised to a0 = 1: (b0, b1, b2, a1, a2).
        self._sections = [
            (b0 / a0, b1 / a0, b2 / a0, a1 / a0, a2 / a0) for b0, b1, b2, a0, a1, a2 in sections
        ]
        self.channels = channels
        self._state: list[list[float]] | None = None  # per channel: z1, z2 of every section

    @classmethod
    def from_header(cls, prefilter: dict, channels: int) -> CausalLowpass:
        if not isinstance(prefilter, dict) or "sos" not in prefilter:
            raise ConfigError("prefilter: not a filter description with 'sos' coefficients")
        try:
            return cls(prefilter["sos"], channels)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"prefilter: bad 'sos' coefficients ({exc})") from None

    def reset(self) -> None:
        self._state = None

    def _settle(self, x: Sequence[float]) -> list[list[float]]:
        state = []
        for value in x:
            z = []
            for b0, b1, b2, a1, a2 in self._sections:
                gain = (b0 + b1 + b2) / (1.0 + a1 + a2)
                out = gain * value
                z += [b1 * value - a1 * out + (b2 * value - a2 * out), b2 * value - a2 * out]
                value = out
            state.append(z)
        return state

    def step(self, x: Sequence[float]) -> list[float]:
        """Filter one sample of every channel; returns the filtered values."""
        if self._state is None:
            self._state = self._settle(x)
        out = []
        for value, z in zip(x, self._state, strict=True):
            i = 0
            for b0, b1, b2, a1, a2 in self._sections:
                y = b0 * value + z[i]
                z[i] = b1 * value - a1 * y + z[i + 1]
                z[i + 1] = b2 * value - a2 * y
                value = y
                i += 2
            out.append(value)
        return out
