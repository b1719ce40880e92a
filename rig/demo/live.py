"""What the live observer published during an experiment, read back from its log."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rig.export import step_table
from rig.ident.metrics import error_metrics
from rig.vocab import OBS_STATUS, OBSERVED, PRESSURE


@dataclass(frozen=True)
class LiveObserverRun:
    """One experiment's measured pressure and the observer's answers, per step."""

    name: str
    p_eff: np.ndarray  # measured (TCU_Pressure)
    p_eff_pred: np.ndarray  # one-step prediction published for the next step (NaN where invalid)
    p_eff_sim: np.ndarray  # free-run estimate for this step (NaN where invalid)
    residual: (
        np.ndarray
    )  # low-passed measurement minus the previous step's prediction (NaN where invalid)
    latency_p50_ms: np.ndarray  # as the OBS_Status frames reported them
    latency_p99_ms: np.ndarray
    answered: int  # steps that got an OBS_Pressure answer

    @property
    def valid_fraction(self) -> float:
        return float(np.isfinite(self.residual).mean()) if self.residual.size else 0.0

    @property
    def p_eff_model(self) -> np.ndarray:
        """The measurement as the model saw it (low-passed like its training data), where valid.

        The observer publishes the residual against it, so it is the previous
        step's prediction plus this step's residual.
        """
        previous = np.concatenate([[np.nan], self.p_eff_pred[:-1]])
        return previous + self.residual

    def metrics(self) -> dict[str, dict[str, float]]:
        """One-step and free-run errors over the valid steps, against :attr:`p_eff_model`."""
        y = self.p_eff_model
        out = {}
        valid = np.isfinite(y)
        if valid.any():
            out["one_step"] = error_metrics(y[valid], y[valid] - self.residual[valid])
        valid &= np.isfinite(self.p_eff_sim)
        if valid.any():
            out["free_run"] = error_metrics(y[valid], self.p_eff_sim[valid])
        return out


def read_live_run(path: Path) -> LiveObserverRun:
    """The observer's ``OBS_Pressure`` answers and ``OBS_Status`` reports in the log at ``path``."""
    table = step_table(path)
    nan = np.full(len(table), np.nan)

    def col(signal: str, message: str = OBSERVED) -> np.ndarray:
        return table.columns.get(f"{message}.{signal}", nan)

    pred_valid, sim_valid = col("Pred_Valid") == 1, col("Sim_Valid") == 1
    measured = (
        col("Latency_P99", OBS_STATUS) > 0
    )  # 0: no TCU_Pressure answered yet (NaN: no status)
    return LiveObserverRun(
        name=Path(path).stem,
        p_eff=table.column(PRESSURE, "P_Eff"),
        p_eff_pred=np.where(pred_valid, col("P_Eff_Pred"), np.nan),
        p_eff_sim=np.where(sim_valid, col("P_Eff_Sim"), np.nan),
        residual=np.where(sim_valid, col("Residual"), np.nan),
        latency_p50_ms=col("Latency_P50", OBS_STATUS)[measured],
        latency_p99_ms=col("Latency_P99", OBS_STATUS)[measured],
        answered=int(np.isfinite(col("Pred_Valid")).sum()),
    )
