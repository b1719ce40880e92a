"""Per-run control metrics (:func:`run_metrics`) and their table (:func:`metrics_table`).

Errors are measured ``P_Eff`` minus request over the steps with a measurement.

- ``rmse_bar``, ``max_error_bar``: over the whole run;
- ``fill_overshoot_bar``: the highest measured pressure above the request during the
  fill holds (phase ``fill-hold``), 0 if never above; ``None`` without a fill hold;
- ``t90_s``: per *step* (a held phase whose level differs by more than
  :data:`STEP_MIN_BAR` from the request just before it), the time from the step
  until the pressure first covers 90 % of the change; ``settling_s``: until it stays
  within :data:`SETTLE_BAND` of the change (at least :data:`SETTLE_MIN_BAR`) for the
  rest of the phase; ``None`` for a step never reached or never settled;
- ``sol_tv_pct``, ``pcsv_tv_pct``: total variation of the duties (sum of absolute moves);
- ``compute_ms_p50/p99/max``: the controller's time per step (wall, so on a loaded
  machine it includes preemption); ``compute_cpu_ms_p99``: its CPU time per step;
- ``missed_deadlines``, ``failsafe_steps``, ``lost_steps``, ``bad_frames``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rig.control.loop import ControlRun
from rig.vocab import STEP_S

STEP_MIN_BAR = 0.5
SETTLE_BAND = 0.05
SETTLE_MIN_BAR = 0.2
STEP_PHASES = ("hold", "fill-hold", "slip", "release-hold", "open", "step")


def _steps(run: ControlRun) -> list[tuple[int, int, float, float]]:
    """``(start, end, before, target)`` of every step of the request."""
    out = []
    p = run.p_ref
    for name, start, end in run.reference.phases:
        if name not in STEP_PHASES or start == 0 or end - start < 2:
            continue
        before, target = float(p[start - 1]), float(p[start])
        if abs(target - before) > STEP_MIN_BAR and np.allclose(p[start:end], target):
            out.append((start, end, before, target))
    return out


def _rounded(value: float | None, digits: int = 4) -> float | None:
    return None if value is None or not np.isfinite(value) else round(float(value), digits)


def run_metrics(run: ControlRun) -> dict[str, Any]:
    """The metrics of one run (see the module doc), JSON-serialisable."""
    e = run.p_meas - run.p_ref
    ok = np.isfinite(e)
    fill = [(s, t) for name, s, t in run.reference.phases if name == "fill-hold"]
    overshoot = None
    if fill:
        values = [np.nanmax(e[s:t]) for s, t in fill if np.isfinite(e[s:t]).any()]
        overshoot = max(0.0, float(max(values))) if values else None
    t90: list[float | None] = []
    settling: list[float | None] = []
    for start, end, before, target in _steps(run):
        y = run.p_meas[start:end]
        change = target - before
        covered = (y - before) / change
        reached = np.flatnonzero(covered >= 0.9)
        t90.append(float(reached[0] + 1) * STEP_S if len(reached) else None)
        band = max(SETTLE_BAND * abs(change), SETTLE_MIN_BAR)
        outside = np.flatnonzero(~(np.abs(y - target) <= band))
        if len(outside) == 0:
            settling.append(STEP_S)
        elif outside[-1] < len(y) - 1:
            settling.append(float(outside[-1] + 2) * STEP_S)
        else:
            settling.append(None)
    compute = run.compute_s[np.isfinite(run.compute_s)] * 1e3
    quant = np.percentile(compute, [50, 99]) if len(compute) else [np.nan, np.nan]
    cpu = run.compute_cpu_s[np.isfinite(run.compute_cpu_s)] * 1e3
    done_t90 = [v for v in t90 if v is not None]
    done_settle = [v for v in settling if v is not None]
    return {
        "controller": run.controller,
        "feedback": run.feedback,
        "clock": run.clock,
        "reference": run.reference.name,
        "steps": len(run.p_ref),
        "rmse_bar": _rounded(float(np.sqrt(np.mean(e[ok] ** 2))) if ok.any() else None),
        "max_error_bar": _rounded(float(np.abs(e[ok]).max()) if ok.any() else None),
        "fill_overshoot_bar": _rounded(overshoot),
        "t90_s": [_rounded(v, 3) for v in t90],
        "t90_mean_s": _rounded(float(np.mean(done_t90)) if done_t90 else None, 3),
        "settling_s": [_rounded(v, 3) for v in settling],
        "settling_max_s": _rounded(max(done_settle) if done_settle else None, 3),
        "steps_not_settled": sum(v is None for v in settling),
        "sol_tv_pct": _rounded(float(np.abs(np.diff(run.sol)).sum()), 2),
        "pcsv_tv_pct": _rounded(float(np.abs(np.diff(run.pcsv)).sum()), 2),
        "compute_ms_p50": _rounded(quant[0], 4),
        "compute_ms_p99": _rounded(quant[1], 4),
        "compute_ms_max": _rounded(float(compute.max()) if len(compute) else None, 4),
        "compute_cpu_ms_p99": _rounded(float(np.percentile(cpu, 99)) if len(cpu) else None, 4),
        "missed_deadlines": run.missed_deadlines,
        "failsafe_steps": run.failsafe_steps,
        "lost_steps": run.lost_steps,
        "bad_frames": run.bad_frames,
    }


TABLE_COLUMNS = (
    ("controller", "controller", "{}"),
    ("feedback", "feedback", "{}"),
    ("reference", "reference", "{}"),
    ("rmse_bar", "RMSE (bar)", "{:.3f}"),
    ("max_error_bar", "max err (bar)", "{:.2f}"),
    ("fill_overshoot_bar", "fill overshoot (bar)", "{:.3f}"),
    ("t90_mean_s", "t90 mean (s)", "{:.3f}"),
    ("settling_max_s", "settling max (s)", "{:.2f}"),
    ("sol_tv_pct", "SOL TV (%)", "{:.0f}"),
    ("compute_ms_p50", "compute p50 (ms)", "{:.3f}"),
    ("compute_ms_p99", "compute p99 (ms)", "{:.3f}"),
    ("compute_ms_max", "compute max (ms)", "{:.2f}"),
    ("compute_cpu_ms_p99", "CPU p99 (ms)", "{:.3f}"),
    ("missed_deadlines", "missed deadlines", "{}"),
    ("failsafe_steps", "failsafe steps", "{}"),
)


def metrics_table(rows: list[dict[str, Any]]) -> str:
    """A Markdown table of metric rows (``-`` for a metric a run does not have)."""
    head = "| " + " | ".join(label for _, label, _ in TABLE_COLUMNS) + " |"
    rule = "|" + "---|" * len(TABLE_COLUMNS)
    lines = [head, rule]
    for row in rows:
        cells = [
            "-" if row.get(key) is None else fmt.format(row[key]) for key, _, fmt in TABLE_COLUMNS
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
