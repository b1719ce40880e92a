"""``out/report.md``: the identifier's report, how the run was made, what the live observer did."""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path

import can
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from rig import __version__
from rig.demo.live import LiveObserverRun
from rig.demo.result import DemoResult
from rig.ident.report import write_report
from rig.status import fields_text
from rig.vocab import STEP_S


def plot_live(run: LiveObserverRun, path: Path) -> Path:
    """Measured pressure with the live observer's estimates over it, and its residual below."""
    t = np.arange(run.p_eff.size) * STEP_S
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True, height_ratios=(3, 1.4))
    top.plot(t, run.p_eff, color="0.65", lw=0.8, label="measured P_eff (TCU_Pressure)")
    top.plot(
        t,
        run.p_eff_model,
        color="black",
        lw=1.0,
        label="measured, low-passed as the model's training data",
    )
    top.plot(
        t[1:],
        run.p_eff_pred[:-1],
        color="tab:red",
        lw=0.9,
        label="one-step prediction (OBS_Pressure)",
    )
    top.plot(
        t,
        run.p_eff_sim,
        color="tab:blue",
        lw=0.9,
        ls="--",
        label="free-run estimate (OBS_Pressure)",
    )
    top.set_ylabel("pressure (bar)")
    top.set_title(f"{run.name}: live observer on the bus")
    top.legend(loc="best", fontsize=8)
    top.grid(alpha=0.3)
    bottom.plot(t, run.residual, color="tab:red", lw=0.8)
    bottom.set_ylabel("residual (bar)")
    bottom.set_xlabel("time (s)")
    bottom.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _ms(values: np.ndarray) -> str:
    return f"{values.max():.3f}" if values.size else "-"


def diagnosis_section(result: DemoResult, out: Path) -> list[str]:
    """The diagnosis stage's report lines; writes ``out/diagnosis.json`` with its rows."""
    stage = result.diagnosis
    if stage is None:
        return []
    cal = stage.calibration
    (out / "diagnosis.json").write_text(
        json.dumps(
            {
                "calibration": {
                    "path": str(stage.calibration_path),
                    "h1": cal.h1,
                    "h2": cal.h2,
                    "h3": cal.h3 if cal.line_test else None,
                    "training_hours": cal.training_hours,
                    "target_per_hour": cal.target_per_hour,
                    "sources": cal.sources,
                },
                "experiments": stage.rows,
            },
            indent=2,
        )
        + "\n"
    )
    shown = stage.calibration_path
    shown = shown.relative_to(out) if shown.is_relative_to(out) else shown
    return [
        "## Diagnosis",
        "",
        f"The detector (docs/faults.md) was calibrated on the {len(cal.sources)} healthy logs "
        f"above ({cal.training_hours * 3600:.0f} s of traffic; thresholds "
        f"{cal.threshold_text()}, which that traffic never crossed: "
        f"a stated false-alarm rate of {cal.target_per_hour:.3g} per hour) and stored beside "
        f"the models as `{shown}`. "
        "`rig observe` then ran with it on the bus through one sensor, two actuator and one bus "
        "fault at their significant magnitudes and published `OBS_Fault` every step. "
        "Detection and delay are scored from `rig observe --log` on each log; the live alarms "
        "are the `OBS_Fault` frames recorded in it (in lockstep they must be the same, or the "
        "stage fails).",
        "",
        stage.table(),
        "",
    ]


def write_demo_report(result: DemoResult, out: Path) -> Path:
    """Write ``report.md``, ``metrics.json``, the figures and ``observer_live.json`` to ``out``."""
    if result.identified is None:
        raise ValueError("write_demo_report needs the identification's result")
    out.mkdir(parents=True, exist_ok=True)
    path = write_report(
        result.identified, out, title="rig demo: You & Hahn (2012) reproduced on the rig"
    )
    lines = [
        "",
        "## How this run was made",
        "",
        f"- bus: **{result.bus}** ({result.bus_note or 'given on the command line'})",
        f"- clock: **{result.clock}**",
        f"- rig {__version__}, python-can {can.__version__}, Python {platform.python_version()}, "
        f"{platform.system()} {platform.release()}, {time.strftime('%Y-%m-%d %H:%M:%S')}",
        "- every experiment ran `rig tcu` and `rig log` as separate processes, the sender in "
        "`rig demo`; `rig observe` ran through all validation experiments",
        "",
        "| stage | seconds |",
        "|---|---|",
    ]
    lines += [f"| {stage} | {seconds:.1f} |" for stage, seconds in result.stage_seconds.items()]
    lines += [
        "",
        "| experiment | steps | wall s | speed | frames logged | log |",
        "|---|---|---|---|---|---|",
    ]
    for rec in result.experiments:
        shown = rec.log_path.relative_to(out) if rec.log_path.is_relative_to(out) else rec.log_path
        lines.append(
            f"| {rec.preset} | {rec.result.steps} | {rec.result.wall_s:.2f} | "
            f"{rec.result.speed:.1f}x | {rec.frames_logged} | `{shown}` |"
        )
    lines += [
        "",
        "## The live observer",
        "",
        "`rig observe` ran as its own process on the bus with the models identified above and "
        "answered every `TCU_Pressure` with an `OBS_Pressure`. Errors below are computed from the "
        "frames it published, as recorded in the logs. The models were trained on data low-passed "
        "at 10 Hz (zero-phase, offline); live, the observer runs the same Butterworth causally on "
        "the duties and the pressure, so its estimates and residuals are of the low-passed "
        "pressure, and the errors are against the measurement low-passed that way (one-step from "
        "the published residuals, free run from the published virtual-sensor estimate). Latency "
        "is the observer's own measurement from `TCU_Pressure` arrival to `OBS_Pressure` sent, the "
        "largest value its `OBS_Status` frames reported during the experiment.",
        "",
        f"Observer summary at stop: {fields_text(result.observer_stats) or '-'}",
        "",
        "| experiment | answered | valid % | one-step RMSE / p99 (bar) | "
        "free-run RMSE / max (bar) | latency p50 / p99 (ms) |",
        "|---|---|---|---|---|---|",
    ]
    live_json = {}
    for run in result.live:
        m = run.metrics()
        one, free = m.get("one_step"), m.get("free_run")
        live_json[run.name] = {
            "answered": run.answered,
            "pressure_frames": int(run.p_eff.size),
            "valid_fraction": run.valid_fraction,
            "metrics": m,
            "latency_p50_ms_max": float(run.latency_p50_ms.max())
            if run.latency_p50_ms.size
            else None,
            "latency_p99_ms_max": float(run.latency_p99_ms.max())
            if run.latency_p99_ms.size
            else None,
        }
        lines.append(
            f"| {run.name} | {run.answered} / {run.p_eff.size} | {100 * run.valid_fraction:.1f} | "
            + (f"{one['rmse']:.3f} / {one['p99_abs']:.3f}" if one else "-")
            + " | "
            + (f"{free['rmse']:.3f} / {free['max_abs']:.3f}" if free else "-")
            + " | "
            + f"{_ms(run.latency_p50_ms)} / {_ms(run.latency_p99_ms)} |"
        )
    lines.append("")
    for run in result.live:
        figure = plot_live(run, out / f"live_{run.name}.png")
        lines += [f"![live {run.name}]({figure.name})", ""]
    (out / "observer_live.json").write_text(json.dumps(live_json, indent=2) + "\n")
    if result.diagnosis is not None:
        lines += diagnosis_section(result, out)
    if result.suite_section:
        lines += [result.suite_section, ""]
    if result.control_rows:
        lines += [
            "## Closed-loop control",
            "",
            "`rig control` on the shift presets, over the bus against its own `rig tcu`: PI with "
            "feedforward and MPC on the identified combined model, with the pressure sensor, and "
            "MPC with the model's own free run as a virtual sensor (docs/control.md).",
            "",
            result.control_table,
            "",
        ]
        for figure in result.control_figures:
            shown = figure.relative_to(out) if figure.is_relative_to(out) else figure
            lines += [f"![{figure.stem}]({shown})", ""]
    with path.open("a") as report:
        report.write("\n".join(lines) + "\n")
    return path
