"""Diagnosis over recorded frames: the offline observer (:mod:`rig.observer.offline`), whose
core runs the :class:`~rig.diagnosis.detector.Detector` exactly as the live daemon does.

Bus events are what the observer's E2E receiver already counts:
frames failing their CRC, DLC or range check, repeated or skipped counters, ``Step_Tick``
gaps, and stale command pairings; the core hands the detector, with each estimate, how many
came since the previous one.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

from rig.codec import Codec
from rig.diagnosis.detector import Alarm, Calibration, calibrate
from rig.observer.core import StepModel
from rig.observer.offline import OfflineRun, observe_frames


@dataclass(frozen=True)
class Diagnosis:
    """An observer run with the detector (one row per estimate): residuals, the test
    statistics, the ``OBS_Fault.Fault_Class`` code per step (0 without alarm) and the alarms."""

    run: OfflineRun
    calibration: Calibration
    one_step: np.ndarray
    free_run: np.ndarray
    g1: np.ndarray
    g2: np.ndarray
    fault_class: np.ndarray

    @classmethod
    def of(cls, run: OfflineRun) -> Diagnosis:
        """The diagnosis of a run made with a calibration."""
        if run.calibration is None or run.g1 is None or run.g2 is None or run.fault_class is None:
            raise ValueError(f"{run.source}: the observer ran without a detector calibration")
        one_step, free_run, _ = residuals(run)
        return cls(run, run.calibration, one_step, free_run, run.g1, run.g2, run.fault_class)

    @property
    def alarms(self) -> list[Alarm]:
        return self.run.alarms

    def first_alarm_after(self, step: int) -> Alarm | None:
        """The first alarm raised at or after estimate index ``step``."""
        return next((a for a in self.alarms if a.step >= step), None)

    def peak_level(self, start: int, stop: int) -> float:
        """The larger test statistic over its threshold, at most, over estimates
        ``start:stop`` (above 1: an alarm; 0 while the windows filled)."""
        run = self.run
        assert run.level1 is not None and run.level2 is not None and run.level3 is not None
        window = np.maximum.reduce(
            [run.level1[start:stop], run.level2[start:stop], run.level3[start:stop]]
        )
        return float(window.max()) if len(window) else 0.0

    def index_of_tick(self, tick: int) -> int:
        """Estimate index of step tick ``tick`` (the first at or after it)."""
        return int(np.searchsorted(self.run.step_tick, tick))


def residuals(run: OfflineRun) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(one_step, free_run, operating_point)`` of an observer run; NaN where invalid."""
    valid = run.sim_valid
    one_step = np.where(valid, run.residual, np.nan)
    free_run = np.where(valid, run.p_eff_model - run.p_eff_sim, np.nan)
    return one_step, free_run, np.where(valid, run.p_eff_sim, 0.0)


def calibrate_frames(
    experiments: Iterable[tuple[str, Sequence[can.Message]]],
    model: StepModel,
    codec: Codec | None = None,
    model_sha256: str = "",
    **options,
) -> Calibration:
    """A :class:`Calibration` from healthy ``(name, frames)`` experiments of ``model``, whose
    files' fingerprint (:func:`rig.observer.models.models_fingerprint`) is ``model_sha256``;
    ``options`` go to :func:`rig.diagnosis.detector.calibrate`."""
    codec = codec or Codec()
    runs = []
    names = []
    for name, frames in experiments:
        run = observe_frames(frames, model, codec, name)
        one_step, free_run, op = residuals(run)
        assert run.oil_temp is not None  # observe_frames always records it
        runs.append(
            (one_step, free_run, op, run.oil_temp, run.p_eff, run.p_line, run.pcsv, run.sol)
        )
        names.append(name)
    calibration = calibrate(runs, names, **options)
    calibration.model_sha256 = model_sha256
    return calibration


def diagnose_frames(
    frames: Iterable[can.Message],
    model: StepModel,
    calibration: Calibration,
    codec: Codec | None = None,
    source: str = "frames",
) -> Diagnosis:
    """Run the offline observer with the detector over ``frames``."""
    return Diagnosis.of(observe_frames(frames, model, codec, source, calibration))


def evaluate_log(
    log: str | Path, models: str | Path, calibration: str | Path | Calibration | None = None
) -> Diagnosis:
    """The alarms of the observer with ``models`` over the log ``log``: with the calibration
    ``calibration`` (an object, or a file, which must have been fitted on these models), else
    the models directory's own.

    Raises :class:`~rig.errors.ModelFileError` when no calibration is given and the models
    directory has none, or for a bad or mismatched calibration file.
    """
    from rig.errors import ModelFileError
    from rig.logio import read_frames
    from rig.observer.models import CALIBRATION_FILE, load_calibration_for, load_observer

    models = Path(models)
    loaded = load_observer(models, calibration=calibration is None)
    if calibration is None:
        if loaded.calibration is None:
            raise ModelFileError(f"{models}: no {CALIBRATION_FILE} (no detector calibration)")
        calibration = loaded.calibration
    elif not isinstance(calibration, Calibration):
        calibration = load_calibration_for(Path(calibration), models, loaded.fingerprint)
    return diagnose_frames(read_frames(Path(log)), loaded.model, calibration, source=str(log))
