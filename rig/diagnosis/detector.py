"""Residual evaluation: windowed GLR tests on the observer's one-step and free-run residuals,
and isolation.

Per step the observer gives the one-step residual ``r1`` (``OBS_Pressure.Residual``), the
free-run residual ``r2`` (measured, low-passed, minus ``P_Eff_Sim``) and an operating
point: ``P_Eff_Sim`` (the model's own pressure, so a sensor fault does not move it) and
the oil temperature. Both residuals are normalised by the mean and standard deviation of
healthy training data in the operating point's bin (:class:`Calibration`), then

* ``g1`` = mean of ``z1 ** 2`` over the last ``w1`` steps: the GLR of a variance change of
  the one-step residual (abrupt changes of the measurement: jumps, noise, stuck or lost
  sensor);
* ``g2`` = ``|mean of z2|`` over the last ``w2`` steps: the GLR of a mean change of the
  free-run residual (the plant deviating from the model).

The windows bound the detection delay (``w2`` = 0.25 s); a CUSUM on the free-run residual,
whose healthy model error is strongly autocorrelated, needed thresholds that no fault
crossed within 0.5 s (docs/faults.md). An alarm is raised when ``g1 > h1`` or
``g2 > h2``; the thresholds come from healthy
training data (:func:`calibrate`). Isolation: a bus fault when the E2E checks or the step
ticks reported a bus event (bad CRC, lost, repeated or late frame) within the last
:data:`BUS_WINDOW` steps (never a plant fault then); otherwise a sensor fault when the
one-step statistic leads (``g1/h1 >= g2/h2``: the measurement itself jumped), else an
actuator fault (the plant drifted from the model while the measurement stayed smooth).
"""

from __future__ import annotations

import json
import math
from bisect import bisect_left
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from rig.errors import ConfigError
from rig.faults.spec import FaultClass
from rig.vocab import STEP_S

#: Operating-point bin edges: bar of ``P_Eff_Sim``, and degC of ``TCU_Status.Oil_Temp``.
OP_EDGES = (0.5, 2.0, 4.0, 6.0)
TEMP_EDGES = (30.0, 50.0, 70.0)
#: GLR windows (steps) of the one-step and free-run tests.
W1 = 10
W2 = 25
#: Steps a bus event keeps the bus class (1 s).
BUS_WINDOW = 100
#: Threshold margin over the largest healthy statistic.
MARGIN = 1.25
#: A calibration file larger than this is refused unread.
MAX_CALIBRATION_BYTES = 1 << 20
#: ``OBS_Fault.Fault_Class`` codes.
CLASS_CODES = {None: 0, FaultClass.ACTUATOR: 1, FaultClass.SENSOR: 2, FaultClass.BUS: 3}


@dataclass
class Calibration:
    """Per operating-point bin residual statistics and the two CUSUM thresholds.

    ``training_hours`` of healthy data gave no alarm at ``h1``/``h2`` (the largest
    statistic seen times :data:`MARGIN`): the false-alarm rate it states is
    ``target_per_hour`` = 1 / ``training_hours``.
    """

    edges: list[float]
    temp_edges: list[float]
    mean1: list[float]
    std1: list[float]
    mean2: list[float]
    std2: list[float]
    h1: float = math.inf
    h2: float = math.inf
    w1: int = W1
    w2: int = W2
    training_hours: float = 0.0
    target_per_hour: float = math.inf
    sources: list[str] = field(default_factory=list)

    def bin(self, pressure: float, oil_temp_c: float) -> int:
        """Index of the operating point's bin in the statistics lists."""
        return bisect_left(self.temp_edges, oil_temp_c) * (len(self.edges) + 1) + bisect_left(
            self.edges, pressure
        )

    def save(self, path: str | Path) -> Path:
        """Write the calibration as JSON (atomically)."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(asdict(self), indent=2) + "\n")
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        """Read a calibration file; a bad one raises :class:`ConfigError` naming it."""
        path = Path(path)
        try:
            with path.open("rb") as handle:
                data = handle.read(MAX_CALIBRATION_BYTES + 1)
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read the calibration: {exc.strerror}") from None
        if len(data) > MAX_CALIBRATION_BYTES:
            raise ConfigError(f"{path}: larger than 1 MB: not a diagnosis calibration")
        try:
            raw = json.loads(data)
            calibration = cls(**raw)
        except (ValueError, TypeError) as exc:
            raise ConfigError(f"{path}: not a diagnosis calibration: {exc}") from None
        bins = (len(calibration.edges) + 1) * (len(calibration.temp_edges) + 1)
        lists = (calibration.mean1, calibration.std1, calibration.mean2, calibration.std2)
        if any(len(values) != bins for values in lists) or min(calibration.std1) <= 0:
            raise ConfigError(f"{path}: needs {bins} positive statistics per residual")
        return calibration


@dataclass(frozen=True)
class Alarm:
    """An alarm in force at step ``step``: class, confidence (0-1), onset estimate, statistics."""

    step: int
    fault_class: FaultClass
    confidence: float
    onset_step: int
    g1: float
    g2: float
    new: bool

    @property
    def time_since_onset(self) -> float:
        return (self.step - self.onset_step) * STEP_S

    def signals(self, step_tick: int) -> dict[str, float | int]:
        """The ``OBS_Fault`` signals for this alarm."""
        return {
            "Fault_Detected": 1,
            "Fault_Class": CLASS_CODES[self.fault_class],
            "Fault_Confidence": 100.0 * self.confidence,
            "Time_Since_Onset": self.time_since_onset,
            "Step_Tick": step_tick,
        }


class Detector:
    """GLR detector and isolator; :meth:`update` once per observer step."""

    def __init__(self, calibration: Calibration) -> None:
        self.cal = calibration
        self.step = 0
        self.alarms: list[Alarm] = []
        self.reset()
        self._bus_until = -1
        self._active: Alarm | None = None

    def reset(self) -> None:
        """Forget the statistics (after a gap: the observer re-initialised its model)."""
        self.g1 = self.g2 = 0.0
        self._z1: deque[float] = deque(maxlen=self.cal.w1)
        self._z2: deque[float] = deque(maxlen=self.cal.w2)
        self._sum1 = self._sum2 = 0.0

    def update(
        self,
        one_step_residual: float | None,
        free_run_residual: float | None,
        operating_point: tuple[float, float],
        bus_events: int = 0,
    ) -> Alarm | None:
        """Advance one step; returns the alarm in force, if any (``new`` on the step raised).

        ``operating_point`` is ``(P_Eff_Sim, oil temperature)``. Residuals are ``None``
        while the observer's estimates are invalid; ``bus_events``
        counts the E2E rejects, tick gaps, repeated and late frames since the last call.
        """
        cal = self.cal
        step = self.step
        self.step += 1
        if bus_events:
            self._bus_until = step + BUS_WINDOW
            self.reset()
        if step < self._bus_until:
            return self._raise(step, FaultClass.BUS, 1.0, step)
        if one_step_residual is None or free_run_residual is None:
            self.reset()
            return self._clear()
        b = cal.bin(*operating_point)
        z1 = (one_step_residual - cal.mean1[b]) / cal.std1[b]
        z2 = (free_run_residual - cal.mean2[b]) / cal.std2[b]
        z1 *= z1
        if len(self._z1) == self._z1.maxlen:
            self._sum1 -= self._z1[0]
        if len(self._z2) == self._z2.maxlen:
            self._sum2 -= self._z2[0]
        self._z1.append(z1)
        self._z2.append(z2)
        self._sum1 += z1
        self._sum2 += z2
        if len(self._z2) < cal.w2:  # windows still filling after a (re)start
            return self._clear()
        self.g1 = self._sum1 / cal.w1
        self.g2 = abs(self._sum2) / cal.w2
        e1, e2 = self.g1 / cal.h1, self.g2 / cal.h2
        if max(e1, e2) <= 1.0:
            return self._clear()
        if e1 >= e2:
            fault_class, onset = FaultClass.SENSOR, step - cal.w1 + 1
        else:
            fault_class, onset = FaultClass.ACTUATOR, step - cal.w2 + 1
        confidence = max(e1, e2) / (e1 + e2)
        return self._raise(step, fault_class, confidence, onset)

    def _raise(self, step: int, fault_class: FaultClass, confidence: float, onset: int) -> Alarm:
        new = self._active is None
        alarm = Alarm(
            step,
            fault_class,
            confidence,
            onset if new else self._active.onset_step,  # type: ignore[union-attr]
            self.g1,
            self.g2,
            new,
        )
        if new:
            self.alarms.append(alarm)
        self._active = alarm
        return alarm

    def _clear(self) -> Alarm | None:
        """End the alarm in force; returns ``None`` (no alarm) for :meth:`update`."""
        self._active = None
        return None


def fit_statistics(
    one_step: np.ndarray, free_run: np.ndarray, pressure: np.ndarray, oil_temp: np.ndarray
) -> Calibration:
    """Per-bin mean and standard deviation of healthy residuals (thresholds still infinite)."""
    width = len(OP_EDGES) + 1
    bins = np.searchsorted(TEMP_EDGES, oil_temp) * width + np.searchsorted(OP_EDGES, pressure)
    mean1: list[float] = []
    std1: list[float] = []
    mean2: list[float] = []
    std2: list[float] = []
    for b in range(width * (len(TEMP_EDGES) + 1)):
        mask = bins == b
        if mask.sum() < 100:  # too few samples: fall back to all of them
            mask = np.ones_like(mask)
        for means, stds, values in ((mean1, std1, one_step[mask]), (mean2, std2, free_run[mask])):
            means.append(float(values.mean()))
            stds.append(max(float(values.std()), 1e-6))
    return Calibration(list(OP_EDGES), list(TEMP_EDGES), mean1, std1, mean2, std2)


def calibrate(
    runs: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
    sources: list[str] | None = None,
) -> Calibration:
    """Calibrate on healthy ``runs`` of ``(one_step, free_run, pressure, oil_temp)`` arrays
    (residuals NaN where invalid).

    The statistics are fitted on every valid sample; each threshold is the largest test
    statistic any run reached, times :data:`MARGIN`.
    """
    valid = [np.isfinite(r1) & np.isfinite(r2) for r1, r2, *_ in runs]
    cal = fit_statistics(
        *(np.concatenate([run[i][v] for run, v in zip(runs, valid, strict=True)]) for i in range(4))
    )
    peak1 = peak2 = 0.0
    steps = 0
    for r1, r2, pressure, oil_temp in runs:
        detector = Detector(cal)
        for a, b, c, d in zip(r1, r2, pressure, oil_temp, strict=True):
            detector.update(
                None if not math.isfinite(a) else a, None if not math.isfinite(b) else b, (c, d)
            )
            peak1, peak2 = max(peak1, detector.g1), max(peak2, detector.g2)
        steps += len(r1)
    cal.h1, cal.h2 = MARGIN * max(peak1, 1e-6), MARGIN * max(peak2, 1e-6)
    cal.training_hours = steps * STEP_S / 3600.0
    cal.target_per_hour = 1.0 / cal.training_hours if steps else math.inf
    cal.sources = list(sources or [])
    return cal
