"""Diagnosis over recorded frames: the offline observer (:mod:`rig.observer.offline`), the bus
monitor and the :class:`~rig.diagnosis.detector.Detector`, step by step.

:class:`BusMonitor` sees the same frames as the observer and tells, for each
``TCU_Pressure`` the observer turns into an estimate (valid E2E, counter not repeated),
how many bus events came since the previous one: frames failing their E2E check, repeated
counters, ``Step_Tick`` gaps, and frames answered more than :data:`LATE_S` after their
command (lockstep ticks on the 10 ms grid). The live observer would run the same two
objects on the frames it receives.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

from rig.codec import Codec, CounterCheck
from rig.codec.sequence import REPEATED
from rig.diagnosis.detector import CLASS_CODES, Alarm, Calibration, Detector, calibrate
from rig.errors import E2EError
from rig.observer.core import StepModel
from rig.observer.offline import OfflineRun, observe_frames
from rig.vocab import COMMAND, PRESSURE, STATUS, STEP_S, tick_modulus

#: A lockstep answer later than this after its command is a delayed frame (s).
LATE_S = 2.5 * STEP_S


class BusMonitor:
    """Counts bus events per observer estimate; see the module docstring."""

    def __init__(self, codec: Codec | None = None) -> None:
        self.codec = codec or Codec()
        self.pressure_id = self.codec.frame_id(PRESSURE)
        self.command_id = self.codec.frame_id(COMMAND)
        self.status_id = self.codec.frame_id(STATUS)
        self._modulus = tick_modulus(self.codec, PRESSURE)
        self._counters = CounterCheck()
        self._last_tick: int | None = None
        self._pending = 0
        self._sent_at: dict[int, float] = {}
        self.lockstep = False
        #: The oil temperature of the last ``TCU_Status`` (degC).
        self.oil_temp_c = 40.0
        self.events = 0

    def feed(self, msg: can.Message) -> int | None:
        """Bus events since the last estimate if ``msg`` gives the observer an estimate."""
        if msg.is_extended_id or msg.is_error_frame:
            return None
        if msg.arbitration_id == self.command_id:
            try:
                tick = int(self.codec.decode(msg).signals["Cmd_Tick"])
            except E2EError:
                return None
            self._sent_at[tick] = msg.timestamp
            if len(self._sent_at) > 1024:
                self._sent_at.pop(next(iter(self._sent_at)))
            return None
        if msg.arbitration_id == self.status_id:
            try:
                signals = self.codec.decode(msg).signals
            except E2EError:
                return None
            self.lockstep = bool(signals["Clock_Mode"])
            self.oil_temp_c = float(signals["Oil_Temp"])
            return None
        if msg.arbitration_id != self.pressure_id:
            return None
        try:
            frame = self.codec.decode(msg)
        except E2EError:
            self._event()
            return None
        if self._counters.check(frame) == REPEATED:
            self._event()
            return None
        tick = int(frame.signals["Step_Tick"])
        if self._last_tick is not None and tick != (self._last_tick + 1) % self._modulus:
            self._event()
        self._last_tick = tick
        sent = self._sent_at.get(tick)
        if self.lockstep and sent is not None and msg.timestamp - sent > LATE_S:
            self._event()
        events, self._pending = self._pending, 0
        return events

    def _event(self) -> None:
        self._pending += 1
        self.events += 1


@dataclass
class Diagnosis:
    """The observer run and the detector's trace over it (one row per estimate)."""

    run: OfflineRun
    one_step: np.ndarray
    free_run: np.ndarray
    operating_point: np.ndarray
    oil_temp: np.ndarray
    bus_events: np.ndarray
    g1: np.ndarray
    g2: np.ndarray
    fault_class: np.ndarray  # OBS_Fault.Fault_Class code per step, 0 without alarm
    alarms: list[Alarm]
    calibration: Calibration

    def first_alarm_after(self, step: int) -> Alarm | None:
        """The first alarm raised at or after estimate index ``step``."""
        return next((a for a in self.alarms if a.step >= step), None)

    def index_of_tick(self, tick: int) -> int:
        """Estimate index of step tick ``tick`` (the first at or after it)."""
        return int(np.searchsorted(self.run.step_tick, tick))


def residuals(run: OfflineRun) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(one_step, free_run, operating_point)`` of an observer run; NaN where invalid."""
    valid = run.sim_valid
    one_step = np.where(valid, run.residual, np.nan)
    free_run = np.where(valid, run.p_eff_model - run.p_eff_sim, np.nan)
    return one_step, free_run, np.where(valid, run.p_eff_sim, 0.0)


def observe_with_bus(
    frames: Sequence[can.Message], model: StepModel, codec: Codec, source: str = "frames"
) -> tuple[OfflineRun, np.ndarray, np.ndarray]:
    """The offline observer run over ``frames`` with, per estimate, the bus events since the
    previous one and the oil temperature then."""
    run = observe_frames(frames, model, codec, source)
    monitor = BusMonitor(codec)
    events: list[int] = []
    oil_temp: list[float] = []
    for msg in frames:
        n = monitor.feed(msg)
        if n is not None:
            events.append(n)
            oil_temp.append(monitor.oil_temp_c)
    if len(events) != len(run.step_tick):
        raise AssertionError(f"{source}: bus monitor and observer disagree on the estimates")
    return run, np.array(events, dtype=np.int64), np.array(oil_temp)


def calibrate_frames(
    experiments: Iterable[tuple[str, Sequence[can.Message]]],
    model: StepModel,
    codec: Codec | None = None,
) -> Calibration:
    """A :class:`Calibration` from healthy ``(name, frames)`` experiments."""
    codec = codec or Codec()
    runs = []
    names = []
    for name, frames in experiments:
        run, _, oil_temp = observe_with_bus(frames, model, codec, name)
        one_step, free_run, op = residuals(run)
        runs.append((one_step, free_run, op, oil_temp))
        names.append(name)
    return calibrate(runs, names)


def diagnose_frames(
    frames: Sequence[can.Message],
    model: StepModel,
    calibration: Calibration,
    codec: Codec | None = None,
    source: str = "frames",
) -> Diagnosis:
    """Run the offline observer and the detector over ``frames``."""
    codec = codec or Codec()
    run, events, oil_temp = observe_with_bus(frames, model, codec, source)
    one_step, free_run, op = residuals(run)
    detector = Detector(calibration)
    n = len(events)
    g1 = np.empty(n)
    g2 = np.empty(n)
    classes = np.zeros(n, dtype=np.int8)
    for i in range(n):
        a, b = one_step[i], free_run[i]
        alarm = detector.update(
            None if np.isnan(a) else float(a),
            None if np.isnan(b) else float(b),
            (float(op[i]), float(oil_temp[i])),
            int(events[i]),
        )
        g1[i], g2[i] = detector.g1, detector.g2
        if alarm is not None:
            classes[i] = CLASS_CODES[alarm.fault_class]
    return Diagnosis(
        run, one_step, free_run, op, oil_temp, events, g1, g2, classes, detector.alarms,
        calibration,
    )


def evaluate_log(
    log: str | Path, models: str | Path, calibration: str | Path | Calibration
) -> Diagnosis:
    """The alarms of the observer with ``models`` and ``calibration`` over the log ``log``."""
    from rig.logio import read_frames
    from rig.observer.models import load_observer_model

    model = load_observer_model(Path(models))
    if not isinstance(calibration, Calibration):
        calibration = Calibration.load(calibration)
    frames: Iterable[can.Message] = read_frames(Path(log))
    return diagnose_frames(list(frames), model, calibration, source=str(log))
