"""The offline observer report: ``metrics.json`` in the identifier's shape, a figure, and
with a detector calibration ``diagnosis.json``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from rig.codec import Codec
from rig.diagnosis.detector import CLASS_CODES
from rig.export.align import SegmentedTicks
from rig.logio import read_sidecar
from rig.observer.offline import MODEL_NAME, OfflineRun
from rig.vocab import PRESSURE, STEP_S, tick_modulus


def dataset_name(log_path: str | Path) -> str:
    """The preset recorded in the log's sidecar, else the log's file name without suffix."""
    path = Path(log_path)
    try:
        preset = read_sidecar(path).get("experiment", {}).get("preset")
    except AttributeError:
        preset = None
    return preset if isinstance(preset, str) and preset else path.stem


def write_report(run: OfflineRun, out_dir: Path) -> Path:
    """Write ``out_dir/metrics.json`` (``{dataset: {"rnn": {mode: metrics}}}``) and
    ``out_dir/<dataset>_observer.png``, and for a run with a calibration
    ``out_dir/diagnosis.json`` (:func:`diagnosis_summary`); returns the metrics path."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    dataset = dataset_name(run.source)
    metrics_path = out_dir / "metrics.json"
    metrics = {dataset: {MODEL_NAME: run.metrics()}}
    metrics_path.write_text(json.dumps(metrics, indent=2, sort_keys=True) + "\n")
    plot_run(run, out_dir / f"{dataset}_observer.png", title=dataset)
    if run.calibration is not None:
        summary = json.dumps(diagnosis_summary(run), indent=2, sort_keys=True)
        (out_dir / "diagnosis.json").write_text(summary + "\n")
    return metrics_path


def diagnosis_summary(run: OfflineRun) -> dict[str, object]:
    """The diagnosis of a run made with a calibration: the calibration's thresholds and
    stated false-alarm rate, the steps in alarm per class, and every alarm
    (:meth:`OfflineRun.alarm_records`)."""
    cal, classes = run.calibration, run.fault_class
    if cal is None or classes is None:
        raise ValueError(f"{run.source}: the observer ran without a detector calibration")
    codes = {str(c): code for c, code in CLASS_CODES.items() if c is not None}
    return {
        "calibration": {
            "h1": cal.h1,
            "h2": cal.h2,
            "h3": cal.h3 if cal.line_test else None,
            "training_hours": cal.training_hours,
            "target_per_hour": cal.target_per_hour,
        },
        "steps": len(classes),
        "steps_in_alarm": {name: int((classes == code).sum()) for name, code in codes.items()},
        "alarms": run.alarm_records(),
    }


def plant_time(
    step_tick: np.ndarray,
    modulus: int,
    step: float = STEP_S,
    timestamp: np.ndarray | None = None,
) -> np.ndarray:
    """Seconds of plant time from the ``Step_Tick`` that wraps at ``modulus`` (lockstep logs
    run faster than real time).

    A run that restarts the tick (the log aligner's segment rule, with the frames'
    ``timestamp`` where given) continues the axis one step after the previous run ends,
    so the runs of one log sit side by side instead of 655 s apart.
    """
    ticks = SegmentedTicks(modulus)
    out = np.empty(len(step_tick), dtype=float)
    segment, first, offset = -1, 0, 0.0
    for i, raw in enumerate(step_tick):
        seg, n = ticks.feed(raw, 0.0 if timestamp is None else float(timestamp[i]))
        if seg != segment:
            offset = out[i - 1] + step if i else 0.0
            segment, first = seg, n
        out[i] = offset + (n - first) * step
    return out


def plot_run(run: OfflineRun, path: Path, title: str) -> Path:
    """Measurement with the one-step prediction and the free-run estimate, and their errors."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = plant_time(run.step_tick, tick_modulus(Codec(), PRESSURE), timestamp=run.timestamp)
    valid = run.sim_valid
    one_step = np.where(valid, run.one_step_prediction(), np.nan)
    free_run = np.where(valid, run.p_eff_sim, np.nan)
    fig, (ax_p, ax_e) = plt.subplots(2, 1, figsize=(10, 6), sharex=True, height_ratios=(2, 1))
    ax_p.plot(t, run.p_eff, color="0.6", lw=0.8, label="measured P_eff")
    ax_p.plot(
        t, run.p_eff_model, color="black", lw=1.0, label="measured, low-passed as in training"
    )
    ax_p.plot(t, one_step, color="tab:blue", lw=0.8, label="one-step prediction")
    ax_p.plot(t, free_run, color="tab:orange", lw=0.8, label="free-run estimate")
    ax_p.set_ylabel("pressure (bar)")
    ax_p.legend(loc="best", fontsize=8)
    ax_p.set_title(f"observer on {title}")
    ax_e.plot(
        t, np.where(valid, run.residual, np.nan), color="tab:blue", lw=0.8, label="one-step error"
    )
    ax_e.plot(t, run.p_eff_model - free_run, color="tab:orange", lw=0.8, label="free-run error")
    invalid = ~valid
    if invalid.any():
        ax_e.fill_between(
            t,
            0,
            1,
            where=invalid,
            color="0.85",
            transform=ax_e.get_xaxis_transform(),
            label="not valid",
        )
    ax_e.set_xlabel("plant time (s, from Step_Tick)")
    ax_e.set_ylabel("error (bar)")
    ax_e.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
