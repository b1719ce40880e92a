"""The diagnosis report: detection rate and delay per fault kind and magnitude, false alarms per
hour, the isolation's confusion matrix, and figures of the test statistics over time."""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from rig.diagnosis.evaluate import Diagnosis
from rig.faults.spec import BY_NAME, FaultClass
from rig.vocab import STEP_S

#: A fault counts as detected when an alarm is raised within this time of its onset (s).
HORIZON_S = 0.5
#: Detection rate a magnitude needs to count as detectable.
DETECTABLE = 0.95
#: An actuator fault is observable within :data:`HORIZON_S` when it moved ``P_Eff`` or
#: ``P_Line`` by more than this (bar; 5 times the transducers' noise rms) at some step,
#: against the same experiment without it: how visible the fault is in ``TCU_Pressure``
#: at all, whatever detector reads it.
OBSERVABLE_BAR = 0.1
CLASSES = ("actuator", "sensor", "bus", "none")


@dataclass
class Trial:
    """One faulty experiment scored: was the fault detected in time, and isolated right?"""

    kind: str
    fault_class: str
    magnitude: float
    experiment: str
    detected: bool
    delay_s: float | None
    isolated: str
    early_alarms: int  # alarms before the onset: false alarms of the healthy part
    peak_level: float  # the larger test statistic over its threshold, at most, within 0.5 s
    #: Whether the (actuator) fault was observable within 0.5 s (:data:`OBSERVABLE_BAR`) in
    #: ``P_Eff`` and in ``P_Line``, where it was measured.
    observable_eff: bool | None = None
    observable_line: bool | None = None


def score(diagnosis: Diagnosis, record: dict, experiment: str) -> Trial:
    """Score ``diagnosis`` against one fault's ground-truth ``record`` (its ``onset_tick``)."""
    onset = diagnosis.index_of_tick(int(record["onset_tick"]))
    alarm = diagnosis.first_alarm_after(onset)
    horizon = round(HORIZON_S / STEP_S)
    detected = alarm is not None and alarm.step - onset <= horizon
    return Trial(
        kind=record["kind"],
        fault_class=record["fault_class"],
        magnitude=float(record["magnitude"]),
        experiment=experiment,
        detected=detected,
        delay_s=(alarm.step - onset) * STEP_S if alarm is not None and detected else None,
        isolated=str(alarm.fault_class) if detected and alarm is not None else "none",
        early_alarms=sum(1 for a in diagnosis.alarms if a.step < onset),
        peak_level=diagnosis.peak_level(onset, onset + horizon + 1),
    )


@dataclass
class DiagnosisReport:
    """Trials and the healthy runs' false alarms, with the report's tables."""

    trials: list[Trial] = field(default_factory=list)
    healthy_hours: float = 0.0
    false_alarms: int = 0

    @property
    def false_alarms_per_hour(self) -> float:
        return self.false_alarms / self.healthy_hours if self.healthy_hours else math.nan

    def detection(self) -> list[dict[str, object]]:
        """Per kind and magnitude: trials, detection rate, mean and max delay, and the median
        of the trials' peak statistic over its threshold within 0.5 s (1: at the threshold)."""
        groups: dict[tuple[str, float], list[Trial]] = defaultdict(list)
        for trial in self.trials:
            groups[(trial.kind, trial.magnitude)].append(trial)
        rows = []
        for (kind, magnitude), trials in sorted(groups.items()):
            delays = [t.delay_s for t in trials if t.delay_s is not None]
            rows.append(
                {
                    "kind": kind,
                    "class": trials[0].fault_class,
                    "magnitude": magnitude,
                    "significant": magnitude == BY_NAME[kind].significant,
                    "trials": len(trials),
                    "rate": sum(t.detected for t in trials) / len(trials),
                    "mean_delay_s": float(np.mean(delays)) if delays else None,
                    "max_delay_s": float(np.max(delays)) if delays else None,
                    "median_peak_level": float(np.median([t.peak_level for t in trials])),
                    "observable": _share([_either(t) for t in trials]),
                    "observable_eff": _share([t.observable_eff for t in trials]),
                    "observable_line": _share([t.observable_line for t in trials]),
                }
            )
        return rows

    def smallest_detectable(self) -> dict[str, float | None]:
        """Per kind, the smallest magnitude tried that was detected in >= 95 % of trials.

        For kinds whose magnitude is a factor, "smallest" means closest to 1 (no fault).
        """
        out: dict[str, float | None] = {}
        for row in self.detection():
            kind = str(row["kind"])
            out.setdefault(kind, None)
            if float(row["rate"]) >= DETECTABLE:  # type: ignore[arg-type]
                m = float(row["magnitude"])  # type: ignore[arg-type]
                best = out[kind]
                if best is None or _severity(kind, m) < _severity(kind, best):
                    out[kind] = m
        return out

    def significant_detection(self) -> dict[str, float]:
        """Detection rate within 0.5 s at each kind's significant magnitude."""
        return {
            str(r["kind"]): float(r["rate"])  # type: ignore[arg-type]
            for r in self.detection()
            if r["significant"]
        }

    def confusion(self) -> dict[str, dict[str, int]]:
        """``{true class: {isolated class or none: trials}}`` over every trial."""
        matrix = {c: dict.fromkeys(CLASSES, 0) for c in CLASSES[:3]}
        for trial in self.trials:
            matrix[trial.fault_class][trial.isolated] += 1
        return matrix

    @property
    def isolation_accuracy(self) -> float:
        """Share of detected faults isolated to their true class."""
        detected = [t for t in self.trials if t.detected]
        if not detected:
            return math.nan
        return sum(t.isolated == t.fault_class for t in detected) / len(detected)

    def as_dict(self) -> dict[str, object]:
        out: dict[str, object] = {
            "healthy_hours": self.healthy_hours,
            "false_alarms": self.false_alarms,
            "false_alarms_per_hour": self.false_alarms_per_hour,
            "detection": self.detection(),
            "significant_detection": self.significant_detection(),
            "smallest_detectable": self.smallest_detectable(),
            "confusion": self.confusion(),
            "isolation_accuracy": self.isolation_accuracy,
            "trials": [asdict(t) for t in self.trials],
        }
        return out

    def markdown(self) -> str:
        """The report's tables in Markdown."""
        lines = [
            f"False alarms: {self.false_alarms} in {self.healthy_hours:.2f} h of healthy traffic "
            f"({self.false_alarms_per_hour:.2f} per hour)",
            "",
            "| fault | class | magnitude | trials | detected <= 0.5 s | mean delay (s) "
            f"| median peak / threshold | observable <= 0.5 s (> {OBSERVABLE_BAR:g} bar): "
            "either / P_Eff / P_Line |",
            "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |",
        ]
        for row in self.detection():
            delay = row["mean_delay_s"]
            mark = " (significant)" if row["significant"] else ""
            shares = [row[k] for k in ("observable", "observable_eff", "observable_line")]
            observable = (
                "-" if shares[0] is None else " / ".join(f"{100 * float(v):.0f} %" for v in shares)  # type: ignore[arg-type]
            )
            lines.append(
                f"| {row['kind']} | {row['class']} | {row['magnitude']:g}{mark} | {row['trials']} "
                f"| {100 * float(row['rate']):.0f} % | "  # type: ignore[arg-type]
                f"{'-' if delay is None else f'{delay:.2f}'} | {row['median_peak_level']:.2f} | "
                f"{observable} |"
            )
        lines += ["", "Isolation (rows: true class, columns: isolated as):", ""]
        lines += ["| true \\ isolated | " + " | ".join(CLASSES) + " |"]
        lines += ["| --- |" + " ---: |" * len(CLASSES)]
        for true, counts in self.confusion().items():
            lines.append(f"| {true} | " + " | ".join(str(counts[c]) for c in CLASSES) + " |")
        lines += [
            "",
            f"Isolation accuracy of detected faults: {100 * self.isolation_accuracy:.0f} %",
        ]
        smallest = self.smallest_detectable()
        lines += ["", "Smallest magnitude detected in >= 95 % within 0.5 s, as measured:", ""]
        lines += [
            f"- {kind}: {'none of those tried' if m is None else f'{m:g}'}"
            for kind, m in smallest.items()
        ]
        return "\n".join(lines) + "\n"


def _share(flags: list[bool | None]) -> float | None:
    """The share of true ``flags`` among the known ones; ``None`` when none is known."""
    known = [f for f in flags if f is not None]
    return sum(known) / len(known) if known else None


def _either(trial: Trial) -> bool | None:
    """Whether ``trial``'s fault was observable in either pressure, where it was measured."""
    if trial.observable_eff is None or trial.observable_line is None:
        return None
    return trial.observable_eff or trial.observable_line


def observable(
    faulty: dict[int, tuple[float, float]], healthy: dict[int, tuple[float, float]], onset_tick: int
) -> tuple[bool, bool]:
    """Whether a fault moved ``P_Eff``, and ``P_Line``, by more than :data:`OBSERVABLE_BAR` at
    a step within :data:`HORIZON_S` of ``onset_tick``; ``faulty`` and ``healthy`` map each
    ``Step_Tick`` to ``(P_Eff, P_Line)`` of the experiment with and without the fault."""
    eff = line = 0.0
    for tick in range(onset_tick, onset_tick + round(HORIZON_S / STEP_S) + 1):
        if tick in faulty and tick in healthy:
            (e1, l1), (e0, l0) = faulty[tick], healthy[tick]
            eff, line = max(eff, abs(e1 - e0)), max(line, abs(l1 - l0))
    return eff > OBSERVABLE_BAR, line > OBSERVABLE_BAR


def _severity(kind: str, magnitude: float) -> float:
    """How far a magnitude is from no fault (factors from 1, the others from 0)."""
    definition = BY_NAME[kind]
    if definition.fault_class is FaultClass.ACTUATOR or kind == "gain":
        return abs(math.log(magnitude)) if magnitude > 0 else math.inf
    return abs(magnitude)


def plot_trace(diagnosis: Diagnosis, path: str | Path, title: str, onset_tick: int | None) -> Path:
    """A PNG of residuals, the test statistics over their thresholds, and the alarm."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.arange(len(diagnosis.g1)) * STEP_S
    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(9, 6.5))
    axes[0].plot(t, diagnosis.one_step, lw=0.6, label="one-step residual")
    axes[0].plot(t, diagnosis.free_run, lw=0.6, label="free-run residual")
    axes[0].set_ylabel("bar")
    level1, level2 = diagnosis.run.level1, diagnosis.run.level2
    axes[1].plot(t, level1, lw=0.8, label="g1 / h1 (one-step)")
    axes[1].plot(t, level2, lw=0.8, label="g2 / h2 (free-run)")
    if diagnosis.calibration.line_test:
        axes[1].plot(t, diagnosis.run.level3, lw=0.8, label="g3 / h3 (line pressure)")
    axes[1].axhline(1.0, color="k", ls="--", lw=0.8, label="threshold")
    axes[1].set_ylabel("statistic / threshold")
    axes[2].step(t, diagnosis.fault_class, where="post", lw=0.8)
    axes[2].set_yticks([0, 1, 2, 3], ["none", "actuator", "sensor", "bus"])
    axes[2].set_xlabel("s (estimates)")
    if onset_tick is not None:
        onset = diagnosis.index_of_tick(onset_tick) * STEP_S
        for ax in axes:
            ax.axvline(onset, color="r", lw=0.8)
    for ax in axes[:2]:
        ax.legend(loc="upper left", fontsize=7)
    axes[0].set_title(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def campaign_report(
    logs: list[Path], models: str | Path, calibration: str | Path, figures: Path | None = None
) -> DiagnosisReport:
    """Score the logs of ``rig campaign --faults`` against their sidecars' ground truth.

    A log whose sidecar lists no fault is healthy: its alarms are false alarms. Each
    listed fault is scored from its ``onset_step`` (the experiment's ``Step_Tick`` in
    lockstep). With ``figures``, a PNG per log is written there.
    """
    from rig.diagnosis.evaluate import evaluate_log
    from rig.logio.sidecar import read_sidecar

    report = DiagnosisReport()
    for log in logs:
        faults = read_sidecar(log).get("faults", [])
        diagnosis = evaluate_log(log, models, calibration)
        if not faults:
            report.false_alarms += len(diagnosis.alarms)
            report.healthy_hours += len(diagnosis.g1) * STEP_S / 3600.0
        for record in faults:
            report.trials.append(
                score(diagnosis, {**record, "onset_tick": record["onset_step"]}, log.name)
            )
        if figures is not None:
            onset = faults[0]["onset_step"] if faults else None
            plot_trace(diagnosis, figures / f"{log.name}.png", log.name, onset)
    return report
