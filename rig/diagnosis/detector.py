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
crossed within 0.5 s (docs/faults.md). With a baseline window ``w0`` > 0, ``g2`` is instead
``|mean of z2 over the last w2 steps - mean of z2 over the w0 steps before them|``: a change of
the free-run residual against its recent level, so that a slow model bias is not a fault.
An alarm is raised when ``g1 > h1[b]`` or ``g2 > h2[b]``, ``b`` the step's operating-point
bin; the thresholds come from healthy training data (:func:`calibrate`): by default one per
test and activity level, or one per test, or per bin.

Beside the two model-based tests, a signal check needs no model: a frozen measurement. A
healthy transducer's noise moves the received ``P_Eff`` by several of its 1 mbar steps from
one frame to the next, so ``frozen_steps`` identical values in a row (calibrated on the
healthy data: twice the longest run it holds, at least :data:`FROZEN_MIN`) are a stuck or
lost sensor wherever the plant is, moving or not. A calibration whose healthy data repeats
itself for longer than :data:`FROZEN_MAX` steps (a noise-free simulation, a coarse sensor)
switches the check off (``frozen_steps`` 0).

A third test watches the line pressure, which the observer's model does not predict: a
parity equation fitted on the healthy data, linear in the last ``P_Line`` values and duties
(per oil-temperature bin), predicts each step's ``P_Line``; ``g3`` = ``|mean of z3|`` over the
last ``w2`` steps of its normalised residual. The MPC side's faults (pump wear, a sticking
regulator) show there first, and no ``P_Eff`` sensor fault moves it.

Isolation: a bus fault when the E2E checks or the step ticks reported a bus event (bad CRC,
lost, repeated or late frame) within the last :data:`BUS_WINDOW` steps (never a plant fault
then); otherwise a sensor fault when the measurement is frozen; an actuator fault when the
line-pressure test raised; a sensor fault when the one-step statistic leads (``g1/h1 >=
g2/h2``: the measurement itself jumped), else an actuator fault (the plant drifted from the
model while the measurement stayed smooth).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numba import njit

from rig.errors import ConfigError
from rig.faults.spec import FaultClass
from rig.vocab import STEP_S

#: Operating-point bin edges: bar of ``P_Eff_Sim``, and degC of ``TCU_Status.Oil_Temp``.
OP_EDGES = (0.5, 2.0, 4.0, 6.0)
TEMP_EDGES = (30.0, 50.0, 70.0)
#: Activity bin edges (bar per step): the model's own pressure rate ``|dP_Eff_Sim|``, held at
#: its peak and decaying by :data:`ACTIVITY_DECAY` per step (about 0.25 s), so that a window
#: just after a transient is still judged as a transient's.
ACTIVITY_EDGES = (0.002, 0.01, 0.04)
ACTIVITY_DECAY = 0.96
#: GLR windows (steps) of the one-step and free-run tests.
W1 = 10
W2 = 25
#: Steps a bus event keeps the bus class (1 s).
BUS_WINDOW = 100
#: Threshold margin over the largest healthy statistic.
MARGIN = 1.25
#: The free-run test's baseline window (steps) :func:`calibrate` gives by default.
DEFAULT_BASELINE = 0
#: Healthy training steps a bin needs for thresholds of its own (else the global ones).
MIN_BIN_STEPS = 6000
#: Bounds of the frozen-measurement check's calibrated length (steps): at least 0.1 s, and
#: off when the healthy data repeats a value for more than 0.5 s, the detection bar.
FROZEN_MIN = 10
FROZEN_MAX = 50
#: The line-pressure test's orders :func:`calibrate` fits by default: ``P_Line`` lags, duty lags;
#: their bound; and the healthy steps its fit needs (fewer: the test is off).
LINE_ORDERS = (3, 3)
MAX_LINE_ORDER = 16
MIN_LINE_ROWS = 100
#: The calibration file format: 1 (global thresholds, no baseline window: files without a
#: ``version``), 2 (activity bins, the baseline window ``w0`` and, optionally, per-bin
#: thresholds ``h1_bin``/``h2_bin``) or 3 (and the frozen-measurement check's
#: ``frozen_steps``; 0 in files of versions 1 and 2) or 4 (and the line-pressure test; off in
#: files of versions 1-3).
CALIBRATION_VERSION = 4
#: ``OBS_Fault.Fault_Class`` codes.
CLASS_CODES = {None: 0, FaultClass.ACTUATOR: 1, FaultClass.SENSOR: 2, FaultClass.BUS: 3}
#: The ``OBS_Fault`` signals that change from step to step while an alarm is in force; the
#: others follow from its class.
ALARM_VARYING = ("Fault_Confidence", "Time_Since_Onset", "Step_Tick")
#: The ``kind`` of a calibration file in the model file format (:mod:`rig.diagnosis.calfile`).
CALIBRATION_KIND = "diagnosis"


@dataclass
class Calibration:
    """Per operating-point bin residual statistics and the two GLR thresholds.

    ``training_hours`` of healthy data gave no alarm at ``h1``/``h2`` (the largest
    statistic seen times :data:`MARGIN`) nor at the per-bin thresholds ``h1_bin``/``h2_bin``
    (the same in each bin with :data:`MIN_BIN_STEPS` of data, else ``h1``/``h2``; empty: the
    global ones everywhere, as in a version 1 file): the false-alarm rate it states is
    ``target_per_hour`` = 1 / ``training_hours``. ``w0`` is the free-run test's baseline window
    (0: none, the residual's mean itself is tested). ``frozen_steps`` identical measurements
    in a row are a frozen sensor (0: the check is off). The line-pressure test (``line_na``
    > 0) predicts ``P_Line`` one step ahead from its last ``line_na`` values and the last
    ``line_nb`` duties (:func:`line_regressors`), with coefficients ``line_theta`` per oil
    temperature bin; its residual is normalised by ``mean3``/``std3`` per bin and held to
    ``h3`` (per bin: ``h3_bin``). ``model_sha256`` names the models whose
    residuals it was fitted on (:func:`rig.observer.models.models_fingerprint`); the
    observer refuses it beside other models. It is stored as ``diagnosis.npz`` in the
    models directory, in the model file format (:mod:`rig.diagnosis.calfile`).
    """

    kind = CALIBRATION_KIND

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
    w0: int = 0
    frozen_steps: int = 0
    activity_edges: list[float] = field(default_factory=list)
    h1_bin: list[float] = field(default_factory=list)
    h2_bin: list[float] = field(default_factory=list)
    line_na: int = 0
    line_nb: int = 0
    line_theta: list[float] = field(default_factory=list)
    mean3: list[float] = field(default_factory=list)
    std3: list[float] = field(default_factory=list)
    h3: float = math.inf
    h3_bin: list[float] = field(default_factory=list)
    training_hours: float = 0.0
    target_per_hour: float = math.inf
    sources: list[str] = field(default_factory=list)
    model_sha256: str = ""

    def save(self, path: str | Path) -> Path:
        """Write the calibration as a model-format file (atomically); returns its path."""
        from rig.diagnosis.calfile import save_calibration

        return save_calibration(self, path)

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        """Read a calibration file through the model loader; a bad one raises
        :class:`~rig.errors.ModelFileError` naming the file and the field."""
        from rig.diagnosis.calfile import load_calibration

        return load_calibration(path)

    @property
    def bins(self) -> int:
        """Operating-point bins: ``(len(edges) + 1) * (len(temp_edges) + 1) *
        (len(activity_edges) + 1)``."""
        return (len(self.edges) + 1) * (len(self.temp_edges) + 1) * (len(self.activity_edges) + 1)

    @property
    def per_bin(self) -> bool:
        """Whether any test holds per-bin thresholds (``h1_bin``, ``h2_bin`` or ``h3_bin``)."""
        return bool(self.h1_bin or self.h2_bin or self.h3_bin)

    def thresholds(self) -> tuple[list[float], list[float]]:
        """The thresholds ``g1`` and ``g2`` are held to in each bin."""
        n = self.bins
        return (self.h1_bin or [self.h1] * n, self.h2_bin or [self.h2] * n)

    @property
    def line_test(self) -> bool:
        """Whether the calibration has the line-pressure test (``line_na`` > 0)."""
        return self.line_na > 0

    def threshold_text(self) -> str:
        """The global thresholds for a person: ``h1 74.2, h2 10.1, h3 1.81 (line pressure)``."""
        text = f"h1 {self.h1:.3g}, h2 {self.h2:.3g}"
        return text + (f", h3 {self.h3:.3g} (line pressure)" if self.line_test else "")

    def line_thresholds(self) -> list[float]:
        """The threshold ``g3`` is held to in each bin (none without the line test)."""
        return (self.h3_bin or [self.h3] * self.bins) if self.line_test else []


class Alarm(NamedTuple):
    """An alarm in force at step ``step``: class, confidence (0-1), onset estimate, statistics.

    A named tuple: one is made per step while an alarm is in force, and a tuple is the
    cheapest immutable record to make.
    """

    step: int
    fault_class: FaultClass
    confidence: float
    onset_step: int
    g1: float
    g2: float
    new: bool
    g3: float = 0.0

    def varying(self, step_tick: int) -> tuple[float, float, int]:
        """The values of the :data:`ALARM_VARYING` signals at this step: confidence (%),
        time since onset (s), ``step_tick``."""
        return 100.0 * self.confidence, (self.step - self.onset_step) * STEP_S, step_tick

    def signals(self, step_tick: int) -> dict[str, float | int]:
        """The ``OBS_Fault`` signals for this alarm."""
        return {
            "Fault_Detected": 1,
            "Fault_Class": CLASS_CODES[self.fault_class],
            **dict(zip(ALARM_VARYING, self.varying(step_tick), strict=True)),
        }


# The packed detector state: scalars, then the calibration's lists and the two windows (the
# free-run one holds the test window's w2 steps and the baseline's w0 before them).
(S_W1, S_W2, S_NE, S_NT, S_NA, S_W0, S_SUM1, S_SUM2, S_SUM0, S_COUNT) = range(10)
(S_G1, S_G2, S_E1, S_E2, S_PREV, S_ACT, S_BIN) = range(10, 17)
(S_NLA, S_NLB, S_LCOUNT, S_SUM3, S_G3, S_E3) = range(17, 23)
N_SCALARS = 23
# Offsets into the state (the layout array). The line history holds the last ``na`` P_Line
# values, then the last ``nb`` PCSV and ``nb`` SOL duties (as fractions), newest first.
(L_EDGES, L_TEMPS, L_ACTS, L_MEAN1, L_STD1, L_MEAN2, L_STD2, L_H1, L_H2, L_BUF1, L_BUF2) = range(11)
(L_THETA, L_MEAN3, L_STD3, L_H3, L_LHIST, L_BUF3) = range(11, 17)


@njit(cache=True)
def _glr_step(S, L, r1, r2, pressure, oil_temp, p_line, pcsv, sol):
    """One step of the windowed tests on the packed state ``S``; see :class:`Detector`.

    Returns 0 without alarm (or while the windows fill), else the confidence (0.5-1): positive
    when the one-step test leads (a sensor fault), negative when the free-run test does or the
    line-pressure test raised (an actuator fault).
    """
    ne, nt, na = int(S[S_NE]), int(S[S_NT]), int(S[S_NA])
    ip = 0
    while ip < ne and S[L[L_EDGES] + ip] < pressure:
        ip += 1
    it = 0
    while it < nt and S[L[L_TEMPS] + it] < oil_temp:
        it += 1
    prev = S[S_PREV]
    rate = abs(pressure - prev) if prev == prev else 0.0  # NaN after a (re)start
    activity = max(rate, S[S_ACT] * ACTIVITY_DECAY)
    S[S_PREV], S[S_ACT] = pressure, activity
    ia = 0
    while ia < na and S[L[L_ACTS] + ia] < activity:
        ia += 1
    b = (ia * (nt + 1) + it) * (ne + 1) + ip
    S[S_BIN] = b
    w1, w2, w0 = int(S[S_W1]), int(S[S_W2]), int(S[S_W0])
    e3 = _line_step(S, L, p_line, pcsv, sol, it, b, w2)
    z1 = (r1 - S[L[L_MEAN1] + b]) / S[L[L_STD1] + b]
    z2 = (r2 - S[L[L_MEAN2] + b]) / S[L[L_STD2] + b]
    z1 *= z1
    n = int(S[S_COUNT])
    n2 = w2 + w0  # the free-run ring: test window, then baseline
    i1, i2 = L[L_BUF1] + n % w1, L[L_BUF2] + n % n2
    if n >= w1:
        S[S_SUM1] -= S[i1]
    if w0 > 0 and n >= n2:
        S[S_SUM0] -= S[i2]  # leaves the baseline
    if w0 > 0 and n >= w2:
        leaving = S[L[L_BUF2] + (n - w2) % n2]  # leaves the test window for the baseline
        S[S_SUM2] -= leaving
        S[S_SUM0] += leaving
    elif n >= w2:
        S[S_SUM2] -= S[i2]
    S[i1] = z1
    S[i2] = z2
    S[S_SUM1] += z1
    S[S_SUM2] += z2
    n += 1
    S[S_COUNT] = n
    e1 = e2 = 0.0
    if n >= max(n2, w1):  # else the windows are still filling after a (re)start
        g1 = S[S_SUM1] / w1
        g2 = abs(S[S_SUM2] / w2 - (S[S_SUM0] / w0 if w0 > 0 else 0.0))
        e1, e2 = g1 / S[L[L_H1] + b], g2 / S[L[L_H2] + b]
        S[S_G1], S[S_G2], S[S_E1], S[S_E2] = g1, g2, e1, e2
    if e3 > 1.0:  # the line pressure left its parity equation: no P_Eff sensor fault does that
        share = e3 / (e1 + e3)  # against the one-step test's evidence, at least 0.5 (NaN: 0.5)
        return -share if share >= 0.5 else -0.5
    if max(e1, e2) <= 1.0:
        return 0.0
    return e1 / (e1 + e2) if e1 >= e2 else -e2 / (e1 + e2)


@njit(cache=True)
def _line_step(S, L, p_line, pcsv, sol, it, b, w2):
    """The line-pressure test's step (temperature bin ``it``, operating-point bin ``b``):
    ``P_Line`` against its parity equation's one-step prediction; returns ``g3`` over its
    threshold (0 while the history or the window fills, or with the test off)."""
    na, nb = int(S[S_NLA]), int(S[S_NLB])
    if na == 0:
        return 0.0
    if p_line != p_line:  # no line measurement: the history starts afresh
        S[S_LCOUNT] = S[S_SUM3] = S[S_E3] = S[S_G3] = 0.0
        return 0.0
    h = L[L_LHIST]
    for j in range(nb - 1, 0, -1):  # this step's duties enter at lag 0
        S[h + na + j] = S[h + na + j - 1]
        S[h + na + nb + j] = S[h + na + nb + j - 1]
    S[h + na] = pcsv * 0.01
    S[h + na + nb] = sol * 0.01
    m = int(S[S_LCOUNT])
    pre = max(na, nb - 1)
    e3 = 0.0
    if m >= pre:
        nth = na + 2 * nb + 1
        th = L[L_THETA] + it * nth
        predicted = S[th + nth - 1]
        for j in range(nth - 1):
            predicted += S[th + j] * S[h + j]
        z3 = (p_line - predicted - S[L[L_MEAN3] + b]) / S[L[L_STD3] + b]
        if not abs(z3) < 1e300:  # NaN or overflow (extreme coefficients): start afresh
            S[S_LCOUNT] = S[S_SUM3] = S[S_E3] = S[S_G3] = 0.0
            return 0.0
        k = m - pre
        i3 = L[L_BUF3] + k % w2
        if k >= w2:
            S[S_SUM3] -= S[i3]
        S[i3] = z3
        S[S_SUM3] += z3
        if k + 1 >= w2:
            g3 = abs(S[S_SUM3]) / w2
            e3 = g3 / S[L[L_H3] + b]
            S[S_G3] = g3
    for j in range(na - 1, 0, -1):
        S[h + j] = S[h + j - 1]
    S[h] = p_line
    S[S_LCOUNT] = m + 1
    S[S_E3] = e3
    return e3


def _pack(cal: Calibration) -> tuple[np.ndarray, np.ndarray]:
    """The detector state for ``cal``: the float64 state and its int64 layout.

    Raises :class:`~rig.errors.ConfigError` for line-test arrays that do not fit its orders
    (the compiled kernel does not check its indices)."""
    check_line_orders(cal.line_na, cal.line_nb)
    if cal.line_test:
        sizes = {
            "line_theta": (len(cal.temp_edges) + 1) * (cal.line_na + 2 * cal.line_nb + 1),
            "mean3": cal.bins,
            "std3": cal.bins,
            "h3_bin": len(cal.h3_bin) and cal.bins,
        }
        for name, size in sizes.items():
            if len(getattr(cal, name)) != size:
                raise ConfigError(
                    f"calibration: {name} has {len(getattr(cal, name))} values, "
                    f"orders ({cal.line_na}, {cal.line_nb}) need {size}"
                )
    parts = [cal.edges, cal.temp_edges, cal.activity_edges]
    parts += [cal.mean1, cal.std1, cal.mean2, cal.std2]
    parts += [*cal.thresholds(), [0.0] * cal.w1, [0.0] * (cal.w2 + cal.w0)]
    parts += [cal.line_theta, cal.mean3, cal.std3, cal.line_thresholds()]
    parts += [[0.0] * (cal.line_na + 2 * cal.line_nb), [0.0] * cal.w2]
    layout = np.cumsum([N_SCALARS] + [len(p) for p in parts[:-1]]).astype(np.int64)
    state = np.zeros(N_SCALARS + sum(len(p) for p in parts))
    for offset, values in zip(layout, parts, strict=True):
        state[offset : offset + len(values)] = values
    state[[S_W1, S_W2, S_NE, S_NT, S_NA, S_W0, S_NLA, S_NLB]] = (
        cal.w1,
        cal.w2,
        len(cal.edges),
        len(cal.temp_edges),
        len(cal.activity_edges),
        cal.w0,
        cal.line_na,
        cal.line_nb,
    )
    state[S_PREV] = math.nan
    return state, layout


class Detector:
    """Windowed GLR detector and isolator; :meth:`update` once per observer step.

    Its state is one preallocated float64 array stepped by one compiled function, so a
    step allocates nothing but the :class:`Alarm` in force. The kernel is compiled (or
    loaded from numba's cache) when the detector is made, never on a live step.
    """

    def __init__(self, calibration: Calibration) -> None:
        self.cal = calibration
        self.step = 0
        self.alarms: list[Alarm] = []
        self._state, self._layout = _pack(calibration)
        self._bus_until = -1
        self._active: Alarm | None = None
        self._measured = math.nan
        self._same = 0  # consecutive steps the measurement has held self._measured
        self._frozen_at = calibration.frozen_steps or math.inf  # 0: the check is off
        _glr_step(
            self._state.copy(), self._layout, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        )  # compiled aside

    @property
    def g1(self) -> float:
        """The one-step test statistic (0 while the windows fill)."""
        return float(self._state[S_G1])

    @property
    def g2(self) -> float:
        """The free-run test statistic (0 while the windows fill)."""
        return float(self._state[S_G2])

    @property
    def g3(self) -> float:
        """The line-pressure test statistic (0 while its window fills, or without the test)."""
        return float(self._state[S_G3])

    @property
    def bin(self) -> int:
        """The operating-point bin of the last step the tests ran on."""
        return int(self._state[S_BIN])

    @property
    def levels(self) -> tuple[float, float, float]:
        """``(g1, g2, g3)`` over their thresholds in the step's bin (an alarm above 1)."""
        state = self._state
        return float(state[S_E1]), float(state[S_E2]), float(state[S_E3])

    def reset(self) -> None:
        """Forget the statistics (after a gap: the observer re-initialised its model)."""
        state = self._state
        state[S_SUM1] = state[S_SUM2] = state[S_SUM0] = state[S_COUNT] = 0.0
        state[S_G1] = state[S_G2] = state[S_E1] = state[S_E2] = state[S_ACT] = 0.0
        state[S_LCOUNT] = state[S_SUM3] = state[S_G3] = state[S_E3] = 0.0
        state[S_PREV] = math.nan

    def update(
        self,
        one_step_residual: float | None,
        free_run_residual: float | None,
        operating_point: tuple[float, float],
        bus_events: int = 0,
        measured: float = math.nan,
        line: tuple[float, float, float] = (math.nan, math.nan, math.nan),
    ) -> Alarm | None:
        """Advance one step; returns the alarm in force, if any (``new`` on the step raised).

        ``operating_point`` is ``(P_Eff_Sim, oil temperature)``. Residuals are ``None``
        while the observer's estimates are invalid; ``bus_events``
        counts the E2E rejects, tick gaps, repeated and late frames since the last call;
        ``measured`` is the step's received ``P_Eff`` (NaN: unknown) and ``line`` its
        ``(P_Line, PCSV duty, SOL duty)`` (a NaN ``P_Line``: unknown, the line test restarts).
        """
        step = self.step
        self.step += 1
        if measured == self._measured:
            self._same += 1
        else:
            self._measured, self._same = measured, 1
        if bus_events:
            self._bus_until = step + BUS_WINDOW
            self._same = 1  # frames were lost or late: the run of values is broken
            self.reset()
        if step < self._bus_until:
            return self._raise(step, FaultClass.BUS, 1.0, step)
        if one_step_residual is None or free_run_residual is None:
            self.reset()
            confidence = 0.0
        else:
            confidence = _glr_step(
                self._state,
                self._layout,
                one_step_residual,
                free_run_residual,
                operating_point[0],
                operating_point[1],
                line[0],
                line[1],
                line[2],
            )
        if self._same >= self._frozen_at:
            return self._raise(step, FaultClass.SENSOR, 1.0, step - self._same + 1)
        if confidence > 0.0:
            return self._raise(step, FaultClass.SENSOR, confidence, step - self.cal.w1 + 1)
        if confidence < 0.0:
            return self._raise(step, FaultClass.ACTUATOR, -confidence, step - self.cal.w2 + 1)
        return self._clear()

    def _raise(self, step: int, fault_class: FaultClass, confidence: float, onset: int) -> Alarm:
        active = self._active
        new = active is None
        alarm = Alarm(
            step,
            fault_class,
            confidence,
            onset if active is None else active.onset_step,
            self.g1,
            self.g2,
            new,
            self.g3,
        )
        if new:
            self.alarms.append(alarm)
        self._active = alarm
        return alarm

    def _clear(self) -> Alarm | None:
        """End the alarm in force; returns ``None`` (no alarm) for :meth:`update`."""
        self._active = None
        return None


def step_bins(cal: Calibration, runs) -> list[np.ndarray]:
    """The operating-point bin of every step of ``runs`` (``(one_step, free_run, pressure,
    oil_temp)``), as the detector's kernel finds it; -1 where the residuals are invalid."""
    out = []
    for r1, r2, pressure, oil_temp, *_ in runs:
        detector = Detector(cal)
        bins = np.full(len(r1), -1, dtype=np.int64)
        for i, (a, b, c, d) in enumerate(zip(r1, r2, pressure, oil_temp, strict=True)):
            valid = math.isfinite(a) and math.isfinite(b)
            detector.update(a if valid else None, b if valid else None, (c, d))
            if valid:
                bins[i] = detector.bin
        out.append(bins)
    return out


def check_line_orders(na: int, nb: int) -> None:
    """Refuse line-test orders out of ``0..MAX_LINE_ORDER`` (``nb`` at least 1 with ``na``)."""
    if not (0 <= na <= MAX_LINE_ORDER and (1 if na else 0) <= nb <= MAX_LINE_ORDER):
        raise ConfigError(
            f"line-pressure test orders ({na}, {nb}): need 0 <= na <= {MAX_LINE_ORDER} and, with "
            f"na > 0, 1 <= nb <= {MAX_LINE_ORDER}"
        )


def line_regressors(
    p_line: np.ndarray, pcsv: np.ndarray, sol: np.ndarray, valid: np.ndarray, na: int, nb: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(steps, X, y)`` of the line-pressure parity equation over one run: at step ``k``,
    ``[P_Line[k-1..k-na], PCSV[k..k-nb+1] / 100, SOL[k..k-nb+1] / 100, 1]`` predicts
    ``P_Line[k]``. A step has a row where the detector's history is full: it and the
    ``max(na, nb - 1)`` steps before it have valid residuals and a ``P_Line``."""
    ok = valid & np.isfinite(p_line)
    index = np.arange(len(ok))
    last_bad = np.maximum.accumulate(np.where(ok, -1, index))
    steps = np.flatnonzero(ok & (index - 1 - last_bad >= max(na, nb - 1)))
    columns = [p_line[steps - j] for j in range(1, na + 1)]
    columns += [pcsv[steps - j] * 0.01 for j in range(nb)]
    columns += [sol[steps - j] * 0.01 for j in range(nb)]
    columns.append(np.ones(len(steps)))
    return steps, np.column_stack(columns), p_line[steps]


def fit_line(
    runs: Sequence[tuple[np.ndarray, ...]], valid: list[np.ndarray], na: int, nb: int
) -> tuple[list[float], list[np.ndarray]]:
    """The parity equation's coefficients per oil-temperature bin of :data:`TEMP_EDGES`
    (least squares on that bin's healthy steps, or on all of them where a bin has fewer
    than :data:`MIN_BIN_STEPS`), flattened, and each run's residual (NaN without a row)."""
    rows = [
        line_regressors(run[5], run[6], run[7], ok, na, nb)
        for run, ok in zip(runs, valid, strict=True)
    ]
    temp_bin = [
        np.searchsorted(TEMP_EDGES, run[3][steps])
        for run, (steps, _, _) in zip(runs, rows, strict=True)
    ]
    X = np.concatenate([x for _, x, _ in rows])
    y = np.concatenate([t for _, _, t in rows])
    where = np.concatenate(temp_bin)
    overall = np.linalg.lstsq(X, y, rcond=None)[0]
    theta = [
        np.linalg.lstsq(X[where == it], y[where == it], rcond=None)[0]
        if np.count_nonzero(where == it) >= MIN_BIN_STEPS
        else overall
        for it in range(len(TEMP_EDGES) + 1)
    ]
    residuals = []
    for run, (steps, x, target), it in zip(runs, rows, temp_bin, strict=True):
        r3 = np.full(len(run[0]), np.nan)
        r3[steps] = target - np.einsum("ij,ij->i", x, np.asarray(theta)[it])
        residuals.append(r3)
    return np.concatenate(theta).tolist(), residuals


def fit_statistics(
    one_step: np.ndarray,
    free_run: np.ndarray,
    bins: np.ndarray,
    layout: Calibration,
    line: np.ndarray | None = None,
) -> Calibration:
    """Per-bin mean and standard deviation of valid healthy residuals in the bins of ``layout``
    (thresholds still infinite); with ``line``, of the line residuals too (NaN: none)."""
    series = [one_step, free_run] + ([] if line is None else [line])
    stats: list[tuple[list[float], list[float]]] = [([], []) for _ in series]
    for b in range(layout.bins):
        for (means, stds), values in zip(stats, series, strict=True):
            finite = np.isfinite(values)
            mask = (bins == b) & finite
            if mask.sum() < 100:  # too few samples: fall back to all of them
                mask = finite
            means.append(float(values[mask].mean()))
            stds.append(max(float(values[mask].std()), 1e-6))
    (mean1, std1), (mean2, std2) = stats[:2]
    cal = dataclasses.replace(layout, mean1=mean1, std1=std1, mean2=mean2, std2=std2)
    if line is not None:
        cal.mean3, cal.std3 = stats[2]
    return cal


def longest_repeat(values: np.ndarray) -> int:
    """The most consecutive identical values in ``values`` (NaN never repeats); 0 if empty."""
    if not len(values):
        return 0
    change = np.flatnonzero(np.concatenate(([True], values[1:] != values[:-1], [True])))
    return int(np.diff(change).max())


def frozen_limit(runs_measured: list[np.ndarray]) -> int:
    """The frozen-measurement check's length for healthy measurements ``runs_measured``:
    twice their longest run of identical values, at least :data:`FROZEN_MIN`; 0 (off) when
    that is above :data:`FROZEN_MAX` or there are none."""
    if not runs_measured:
        return 0
    limit = max(FROZEN_MIN, 2 * max(longest_repeat(m) for m in runs_measured))
    return limit if limit <= FROZEN_MAX else 0


def calibrate(
    runs: Sequence[tuple[np.ndarray, ...]],
    sources: list[str] | None = None,
    baseline: int = DEFAULT_BASELINE,
    per_bin: bool = False,
    activity: tuple[float, ...] = ACTIVITY_EDGES,
    margin: float = MARGIN,
    per_activity: bool = True,
    line_orders: tuple[int, int] = LINE_ORDERS,
) -> Calibration:
    """Calibrate on healthy ``runs`` of ``(one_step, free_run, pressure, oil_temp)`` arrays
    (residuals NaN where invalid), with the free-run test's baseline window ``baseline`` and
    the bin edges ``activity`` of the model's activity (empty: no activity bins). A run may
    carry a fifth array, the received ``P_Eff``; the frozen-measurement check is calibrated
    on those (:func:`frozen_limit`) when every run has it, else it is off. A run may carry
    three more, ``P_Line`` and the PCSV and SOL duties; when every run has them, the
    line-pressure test is fitted with the orders ``line_orders`` (``(na, nb)``; ``na`` 0: off),
    else it is off.

    The statistics are fitted on every valid sample; each threshold is the largest test
    statistic any run reached, times ``margin``: over all steps (``h1``, ``h2``, ``h3``) and,
    with ``per_activity`` (the default), over the steps of each activity level (all its
    pressure and oil bins together) that had :data:`MIN_BIN_STEPS` of them, or with
    ``per_bin``, over the steps of each bin that had as many (the global ones elsewhere). With
    neither, or without activity bins, the global thresholds hold everywhere.
    """
    acts = [float(a) for a in activity]
    n = (len(OP_EDGES) + 1) * (len(TEMP_EDGES) + 1) * (len(acts) + 1)
    layout = Calibration(
        list(OP_EDGES), list(TEMP_EDGES), [0.0] * n, [1.0] * n, [0.0] * n, [1.0] * n, w0=baseline
    )
    layout.activity_edges = acts
    bins = step_bins(layout, runs)
    valid = [b >= 0 for b in bins]
    na, nb = line_orders
    check_line_orders(na, nb)
    lines = na > 0 and all(len(run) > 7 for run in runs)
    line_residuals: list[np.ndarray] = []
    if lines:
        theta, line_residuals = fit_line(runs, valid, na, nb)
        lines = sum(int(np.isfinite(r).sum()) for r in line_residuals) >= MIN_LINE_ROWS
        if lines:
            layout.line_na, layout.line_nb, layout.line_theta = na, nb, theta
    cal = fit_statistics(
        np.concatenate([run[0][v] for run, v in zip(runs, valid, strict=True)]),
        np.concatenate([run[1][v] for run, v in zip(runs, valid, strict=True)]),
        np.concatenate([b[v] for b, v in zip(bins, valid, strict=True)]),
        layout,
        np.concatenate([r[v] for r, v in zip(line_residuals, valid, strict=True)])
        if lines
        else None,
    )
    peaks = np.zeros((3, n))
    count = np.zeros(n, dtype=np.int64)
    steps = 0
    for run, ok in zip(runs, valid, strict=True):
        r1, r2, pressure, oil_temp = run[:4]
        line = run[5:8] if lines else (np.full(len(r1), np.nan),) * 3
        detector = Detector(cal)
        g = np.zeros((3, len(r1)))
        at = np.zeros(len(r1), dtype=np.int64)
        for i in range(len(r1)):
            detector.update(
                r1[i] if ok[i] else None,
                r2[i] if ok[i] else None,
                (pressure[i], oil_temp[i]),
                line=(line[0][i], line[1][i], line[2][i]),
            )
            g[0, i], g[1, i], g[2, i], at[i] = detector.g1, detector.g2, detector.g3, detector.bin
        for peak, stat in zip(peaks, g, strict=True):
            np.maximum.at(peak, at[ok], stat[ok])
        np.add.at(count, at[ok], 1)
        steps += len(r1)
    globals_ = margin * np.maximum(peaks.max(axis=1), 1e-6)
    cal.h1, cal.h2 = float(globals_[0]), float(globals_[1])
    if lines:
        cal.h3 = float(globals_[2])
    if per_activity and not per_bin:  # each bin: the largest statistic of its activity level
        levels = np.arange(n) // ((len(OP_EDGES) + 1) * (len(TEMP_EDGES) + 1))
        for level in np.unique(levels):
            mask = levels == level
            peaks[:, mask] = peaks[:, mask].max(axis=1, keepdims=True)
            count[mask] = count[mask].sum()
    if per_bin or (per_activity and acts):
        own = count >= MIN_BIN_STEPS
        per = np.where(own, margin * np.maximum(peaks, 1e-6), globals_[:, None])
        cal.h1_bin, cal.h2_bin = per[0].tolist(), per[1].tolist()
        if lines:
            cal.h3_bin = per[2].tolist()
    measured = [run[4] for run in runs if len(run) > 4]
    cal.frozen_steps = frozen_limit(measured) if len(measured) == len(runs) else 0
    cal.training_hours = steps * STEP_S / 3600.0
    cal.target_per_hour = 1.0 / cal.training_hours if steps else math.inf
    cal.sources = list(sources or [])
    return cal
