"""Error metrics and evaluations, the same for every model and mode.

An :class:`ErrorMetrics` is one comparison of a prediction with a measurement; an
:class:`Evaluation` is a model's one-step-ahead and free-run comparisons on one data
set. A campaign's metrics are ``{dataset: {family: Evaluation}}`` (:data:`Metrics`);
:func:`metrics_document` turns them into the ``metrics.json`` layout
``{dataset: {family: {mode: {rmse, max_abs, p99_abs, fit_percent}}}}``. Both types
answer dict-style reads (``evaluation["free_run"]["rmse"]``) as that layout does.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np

from rig.errors import ConfigError

METRIC_KEYS = ("rmse", "max_abs", "p99_abs", "fit_percent")
#: One-step-ahead (series-parallel, from measured outputs) and free run (from the inputs alone).
MODES = ("one_step", "free_run")


@dataclass(frozen=True)
class ErrorMetrics:
    """RMSE, max and 99th-percentile absolute error (output units), and fit (percent)."""

    rmse: float
    max_abs: float
    p99_abs: float
    fit_percent: float

    @classmethod
    def of(cls, y: np.ndarray, yhat: np.ndarray, start: int = 0) -> ErrorMetrics:
        """The errors of ``yhat`` against ``y`` over ``[start:]``.

        fit % = 100 (1 - ||y - yhat|| / ||y - mean(y)||), as in MATLAB's ``compare``; NaN when
        ``y`` is constant there.
        """
        y = np.asarray(y, dtype=float).reshape(-1)[start:]
        yhat = np.asarray(yhat, dtype=float).reshape(-1)[start:]
        if y.shape != yhat.shape or y.size == 0:
            raise ConfigError(
                f"metrics need equal, non-empty series, got {y.shape} and {yhat.shape}"
            )
        e = y - yhat
        spread = float(np.linalg.norm(y - y.mean()))
        fit = 100.0 * (1.0 - float(np.linalg.norm(e)) / spread) if spread > 0 else float("nan")
        a = np.abs(e)
        return cls(
            rmse=float(np.sqrt(np.mean(e**2))),
            max_abs=float(a.max()),
            p99_abs=float(np.percentile(a, 99)),
            fit_percent=fit,
        )

    def as_dict(self) -> dict[str, float]:
        return asdict(self)

    def __getitem__(self, key: str) -> float:
        if key not in METRIC_KEYS:
            raise KeyError(key)
        return float(getattr(self, key))


@dataclass(frozen=True)
class Evaluation:
    """One model on one data set: one step ahead and in free run."""

    one_step: ErrorMetrics
    free_run: ErrorMetrics

    def as_dict(self) -> dict[str, dict[str, float]]:
        return {f.name: getattr(self, f.name).as_dict() for f in fields(self)}

    def __getitem__(self, mode: str) -> ErrorMetrics:
        if mode not in MODES:
            raise KeyError(mode)
        return getattr(self, mode)

    def items(self):
        """``(mode, ErrorMetrics)`` in :data:`MODES` order, as the dict layout iterated."""
        return ((mode, self[mode]) for mode in MODES)


#: A campaign's metrics: ``{dataset: {family: Evaluation}}``.
Metrics = dict[str, dict[str, Evaluation]]


def metrics_document(metrics: Metrics) -> dict[str, dict[str, dict[str, dict[str, float]]]]:
    """``metrics`` in the ``metrics.json`` layout (plain dicts, JSON-ready)."""
    return {
        name: {family: ev.as_dict() for family, ev in per_model.items()}
        for name, per_model in metrics.items()
    }


def error_metrics(y: np.ndarray, yhat: np.ndarray, start: int = 0) -> dict[str, float]:
    """:meth:`ErrorMetrics.of` as a plain dict (the ``metrics.json`` entry for one mode)."""
    return ErrorMetrics.of(y, yhat, start).as_dict()


def rms_reduction(rnn_rmse: float, other_rmse: float) -> float:
    """Percent by which ``rnn_rmse`` is below ``other_rmse``."""
    return 100.0 * (1.0 - rnn_rmse / other_rmse) if other_rmse > 0 else float("nan")
