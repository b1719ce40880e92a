"""``rig observe --log``: the same :class:`Observer` over a recorded log, no bus.

With a calibration the run holds the diagnosis too, computed by the observer core exactly
as the live daemon computes it: the ``OBS_Fault`` class code per step, the two test
statistics, and the alarms raised.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from rig.codec import Codec
from rig.diagnosis.detector import CLASS_CODES, Alarm, Calibration
from rig.errors import LogFormatError
from rig.ident.metrics import error_metrics
from rig.observer.core import DEFAULT_OIL_TEMP_C, Estimate, Observer, StepModel
from rig.observer.stats import ObserverStats

#: The observer's predictions are reported under this model name (the identifier's RNN).
MODEL_NAME = "rnn"


@dataclass(frozen=True)
class OfflineRun:
    """Every estimate of one run over a log, as arrays (one row per ``TCU_Pressure``).

    ``oil_temp`` is the oil temperature the observer knew at each step, ``p_line`` the received
    ``P_Line`` and ``pcsv``/``sol`` the duties the step ran on (NaN: unknown). With a
    ``calibration``: ``fault_class`` (the ``OBS_Fault.Fault_Class`` code per step, 0 without
    alarm), ``g1``, ``g2`` and ``g3`` (the detector's statistics), ``level1``, ``level2`` and
    ``level3`` (each over its threshold in the step's bin: an alarm above 1) and ``alarms``
    (each alarm once, on the step it was raised); without one, those arrays are ``None`` and
    no alarm.
    """

    source: str
    step_tick: np.ndarray
    timestamp: np.ndarray
    p_eff: np.ndarray
    p_eff_model: np.ndarray
    pred_valid: np.ndarray
    p_eff_pred: np.ndarray
    sim_valid: np.ndarray
    p_eff_sim: np.ndarray
    residual: np.ndarray
    stats: ObserverStats
    frames: int
    seconds: float
    p_line: np.ndarray
    pcsv: np.ndarray
    sol: np.ndarray
    oil_temp: np.ndarray | None = None
    calibration: Calibration | None = None
    fault_class: np.ndarray | None = None
    g1: np.ndarray | None = None
    g2: np.ndarray | None = None
    g3: np.ndarray | None = None
    level1: np.ndarray | None = None
    level2: np.ndarray | None = None
    level3: np.ndarray | None = None
    alarms: list[Alarm] = field(default_factory=list)

    @classmethod
    def from_estimates(
        cls,
        source: str,
        estimates: list[Estimate],
        stats: ObserverStats,
        frames: int,
        seconds: float,
        trace: dict[str, list] | None = None,
        calibration: Calibration | None = None,
        alarms: list[Alarm] | None = None,
    ) -> OfflineRun:
        """The run's arrays from its estimates; ``trace`` holds the per-step ``oil_temp``
        and, with a ``calibration``, ``g1``-``g3`` and ``level1``-``level3``."""

        def column(name: str, dtype=float) -> np.ndarray:
            return np.array([getattr(e, name) for e in estimates], dtype=dtype)

        trace = trace or {}
        diagnosed = calibration is not None
        duties = np.array(
            [e.duties if e.duties is not None else (np.nan, np.nan) for e in estimates], dtype=float
        ).reshape(-1, 2)

        def traced(name: str) -> np.ndarray | None:
            return np.array(trace[name]) if diagnosed else None

        return cls(
            source=source,
            step_tick=column("step_tick", np.int64),
            timestamp=column("timestamp"),
            p_eff=column("p_eff"),
            p_eff_model=column("p_eff_model"),
            pred_valid=column("pred_valid", bool),
            p_eff_pred=column("p_eff_pred"),
            sim_valid=column("sim_valid", bool),
            p_eff_sim=column("p_eff_sim"),
            residual=column("residual"),
            stats=stats,
            frames=frames,
            seconds=seconds,
            p_line=column("p_line"),
            pcsv=duties[:, 0],
            sol=duties[:, 1],
            oil_temp=np.array(trace["oil_temp"]) if "oil_temp" in trace else None,
            calibration=calibration,
            fault_class=np.array(
                [CLASS_CODES[None if e.alarm is None else e.alarm.fault_class] for e in estimates],
                dtype=np.int8,
            )
            if diagnosed
            else None,
            g1=traced("g1"),
            g2=traced("g2"),
            g3=traced("g3"),
            level1=traced("level1"),
            level2=traced("level2"),
            level3=traced("level3"),
            alarms=list(alarms or []),
        )

    @property
    def frames_per_second(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else float("inf")

    def alarm_records(self) -> list[dict[str, Any]]:
        """Each alarm raised, as ``{step_tick, class, confidence, onset_tick}``: the
        ``Step_Tick`` of the ``TCU_Pressure`` it was raised on and of its estimated onset."""
        ticks = self.step_tick
        return [
            {
                "step_tick": int(ticks[alarm.step]),
                "class": str(alarm.fault_class),
                "confidence": alarm.confidence,
                "onset_tick": int(ticks[max(alarm.onset_step, 0)]),
            }
            for alarm in self.alarms
        ]

    def one_step_prediction(self) -> np.ndarray:
        """The prediction made one step earlier for each step (``p_eff_model - residual``)."""
        return self.p_eff_model - self.residual

    def metrics(self) -> dict[str, dict[str, float]]:
        """``{mode: {rmse, max_abs, p99_abs, fit_percent}}`` over the valid steps.

        A step counts when its free-run estimate is valid, which is exactly when
        the one-step prediction made for it was valid too. Errors are against the
        measurement low-passed as the model's training data (``p_eff_model``).
        """
        valid = self.sim_valid
        if not valid.any():
            raise LogFormatError(
                f"{self.source}: the observer never became valid (no complete delay lines)"
            )
        y = self.p_eff_model[valid]
        return {
            "one_step": error_metrics(y, self.one_step_prediction()[valid]),
            "free_run": error_metrics(y, self.p_eff_sim[valid]),
        }


def observe_frames(
    messages: Iterable[can.Message],
    model: StepModel,
    codec: Codec | None = None,
    source: str = "frames",
    calibration: Calibration | None = None,
) -> OfflineRun:
    """Run a fresh :class:`Observer` (with the detector on ``calibration``, if given) over
    ``messages`` as fast as possible."""
    observer = Observer(model, codec, calibration=calibration)
    detector = observer.detector
    estimates: list[Estimate] = []
    names = ("oil_temp", "g1", "g2", "g3", "level1", "level2", "level3")
    trace: dict[str, list] = {name: [] for name in names}
    oil_temp, g1, g2, g3, level1, level2, level3 = (trace[name].append for name in names)
    frames = 0
    started = time.perf_counter()
    for msg in messages:
        frames += 1
        estimate = observer.feed(msg)
        if estimate is not None:
            estimates.append(estimate)
            oil_temp(DEFAULT_OIL_TEMP_C if observer.oil_temp_c is None else observer.oil_temp_c)
            if detector is not None:
                g1(detector.g1)
                g2(detector.g2)
                g3(detector.g3)
                e1, e2, e3 = detector.levels
                level1(e1)
                level2(e2)
                level3(e3)
    seconds = time.perf_counter() - started
    if not estimates:
        raise LogFormatError(f"{source}: no valid TCU_Pressure frames to observe")
    return OfflineRun.from_estimates(
        source,
        estimates,
        observer.stats,
        frames,
        seconds,
        trace,
        calibration,
        None if detector is None else detector.alarms,
    )


def observe_log(
    path: Path,
    model: StepModel,
    codec: Codec | None = None,
    calibration: Calibration | None = None,
) -> OfflineRun:
    """Run the observer over the log at ``path`` (any format :func:`rig.logio.read_frames`
    reads), with the detector on ``calibration`` if given."""
    from rig.logio import read_frames

    return observe_frames(read_frames(path), model, codec, str(path), calibration)
