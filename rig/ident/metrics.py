"""Error metrics, the same for every model and mode."""

from __future__ import annotations

import numpy as np

from rig.errors import ConfigError

METRIC_KEYS = ("rmse", "max_abs", "p99_abs", "fit_percent")


def error_metrics(y: np.ndarray, yhat: np.ndarray, start: int = 0) -> dict[str, float]:
    """RMSE, max and 99th-percentile absolute error, and fit % over ``y[start:]``.

    fit % = 100 (1 - ||y - yhat|| / ||y - mean(y)||), as in MATLAB's ``compare``.
    """
    y = np.asarray(y, dtype=float).reshape(-1)[start:]
    yhat = np.asarray(yhat, dtype=float).reshape(-1)[start:]
    if y.shape != yhat.shape or y.size == 0:
        raise ConfigError(f"metrics need equal, non-empty series, got {y.shape} and {yhat.shape}")
    e = y - yhat
    spread = float(np.linalg.norm(y - y.mean()))
    fit = 100.0 * (1.0 - float(np.linalg.norm(e)) / spread) if spread > 0 else float("nan")
    a = np.abs(e)
    return {
        "rmse": float(np.sqrt(np.mean(e**2))),
        "max_abs": float(a.max()),
        "p99_abs": float(np.percentile(a, 99)),
        "fit_percent": fit,
    }


def rms_reduction(rnn_rmse: float, other_rmse: float) -> float:
    """Percent by which ``rnn_rmse`` is below ``other_rmse``."""
    return 100.0 * (1.0 - rnn_rmse / other_rmse) if other_rmse > 0 else float("nan")
