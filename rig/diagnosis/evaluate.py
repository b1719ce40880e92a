"""Diagnosis over recorded frames: the offline observer (:mod:`rig.observer.offline`) and the
:class:`~rig.diagnosis.detector.Detector`, step by step.

Bus events are what the observer's E2E receiver already counts (:func:`bus_events`):
frames failing their CRC, DLC or range check, repeated or skipped counters, ``Step_Tick``
gaps, and stale command pairings. The detector gets, with each estimate, how many came
since the previous one; the live observer would pass the same count (see docs/faults.md
for the hook).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

from rig.codec import Codec
from rig.diagnosis.detector import CLASS_CODES, Alarm, Calibration, Detector, calibrate
from rig.errors import E2EError, LogFormatError
from rig.observer.core import Estimate, Observer, StepModel
from rig.observer.offline import OfflineRun
from rig.observer.stats import ObserverStats
from rig.vocab import STATUS


def bus_events(stats: ObserverStats) -> int:
    """Bus events the observer has counted since start (rejects, counter skips, gaps, stale)."""
    return sum(stats.rejected.values()) + stats.counter_skips + stats.gaps + stats.stale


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
    frames: Iterable[can.Message], model: StepModel, codec: Codec, source: str = "frames"
) -> tuple[OfflineRun, np.ndarray, np.ndarray]:
    """The offline observer run over ``frames`` (as :func:`rig.observer.offline.observe_frames`)
    with, per estimate, the bus events since the previous one and the oil temperature of the
    last ``TCU_Status`` (40 C before the first)."""
    observer = Observer(model, codec)
    status_id = codec.frame_id(STATUS)
    estimates: list[Estimate] = []
    events: list[int] = []
    oil_temp: list[float] = []
    temp = 40.0
    counted = 0
    n = 0
    started = time.perf_counter()
    for msg in frames:
        n += 1
        estimate = observer.feed(msg)
        if estimate is None:
            if msg.arbitration_id == status_id and not msg.is_extended_id:
                with contextlib.suppress(E2EError):  # a bad one is counted by the observer
                    temp = float(codec.decode(msg).signals["Oil_Temp"])
            continue
        now = bus_events(observer.stats)
        estimates.append(estimate)
        events.append(now - counted)
        oil_temp.append(temp)
        counted = now
    seconds = time.perf_counter() - started
    if not estimates:
        raise LogFormatError(f"{source}: no valid TCU_Pressure frames to observe")
    run = OfflineRun.from_estimates(source, estimates, observer.stats, n, seconds)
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
    columns = zip(
        one_step.tolist(),
        free_run.tolist(),
        op.tolist(),
        oil_temp.tolist(),
        events.tolist(),
        strict=True,
    )
    for i, (a, b, p, temp, count) in enumerate(columns):
        alarm = detector.update(None if a != a else a, None if b != b else b, (p, temp), count)
        g1[i], g2[i] = detector.g1, detector.g2
        if alarm is not None:
            classes[i] = CLASS_CODES[alarm.fault_class]
    return Diagnosis(
        run,
        one_step,
        free_run,
        op,
        oil_temp,
        events,
        g1,
        g2,
        classes,
        detector.alarms,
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
