"""``rig observe --log``: the same :class:`Observer` over a recorded log, no bus."""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

from rig.codec import Codec
from rig.errors import LogFormatError
from rig.ident.metrics import error_metrics
from rig.observer.core import Estimate, Observer, StepModel
from rig.observer.stats import ObserverStats

#: The observer's predictions are reported under this model name (the identifier's RNN).
MODEL_NAME = "rnn"


@dataclass(frozen=True)
class OfflineRun:
    """Every estimate of one run over a log, as arrays (one row per ``TCU_Pressure``)."""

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

    @classmethod
    def from_estimates(
        cls,
        source: str,
        estimates: list[Estimate],
        stats: ObserverStats,
        frames: int,
        seconds: float,
    ) -> OfflineRun:
        def column(name: str, dtype=float) -> np.ndarray:
            return np.array([getattr(e, name) for e in estimates], dtype=dtype)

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
        )

    @property
    def frames_per_second(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else float("inf")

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
) -> OfflineRun:
    """Run a fresh :class:`Observer` over ``messages`` as fast as possible."""
    observer = Observer(model, codec)
    estimates: list[Estimate] = []
    frames = 0
    started = time.perf_counter()
    for msg in messages:
        frames += 1
        estimate = observer.feed(msg)
        if estimate is not None:
            estimates.append(estimate)
    seconds = time.perf_counter() - started
    if not estimates:
        raise LogFormatError(f"{source}: no valid TCU_Pressure frames to observe")
    return OfflineRun.from_estimates(source, estimates, observer.stats, frames, seconds)


def observe_log(path: Path, model: StepModel, codec: Codec | None = None) -> OfflineRun:
    """Run the observer over the log at ``path`` (any format :func:`rig.logio.read_frames`
    reads)."""
    from rig.logio import read_frames

    return observe_frames(read_frames(path), model, codec, source=str(path))
