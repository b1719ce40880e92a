"""The demo's diagnosis stage: calibrate the detector on the demo's healthy traffic, then
score the live observer's ``OBS_Fault`` on a few faulty experiments.

1. Calibration on the healthy logs the demo recorded already (the identification and
   validation experiments; never on the faulty runs it scores), written into the models
   directory as ``diagnosis.npz``, so ``rig observe --models DIR`` diagnoses from then on.
2. ``rig observe`` runs with it on the bus while one sensor fault (``offset``) and two
   actuator faults (``leak`` on the clutch side, ``pump_wear`` on the line-pressure side)
   run in lockstep and one bus fault (``drop``) in realtime, each
   at its documented "significant" magnitude, ``ONSET_S`` into a ``DURATION_S`` experiment
   of ``PRESET``. ``drop`` needs the realtime clock: in lockstep the sender stops at the
   first unanswered step (docs/faults.md).
3. Each log is scored from the live ``OBS_Fault`` frames recorded in it and from
   ``rig observe --log`` on it (:func:`rig.diagnosis.evaluate_log`): detected within 0.5 s,
   delay, isolated class. In lockstep both must give the same alarms: a difference fails
   the stage.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rig.campaign import CampaignConfig, Supervisor, run_campaign
from rig.campaign.faultplan import FaultExperiment
from rig.codec import Codec
from rig.diagnosis.detector import CLASS_CODES, Calibration
from rig.diagnosis.evaluate import calibrate_frames, evaluate_log
from rig.diagnosis.report import HORIZON_S, score
from rig.errors import E2EError, ExperimentError
from rig.faults import FaultSpec
from rig.logio import read_frames, read_sidecar
from rig.observer.models import CALIBRATION_FILE, load_observer
from rig.vocab import OBS_FAULT, Clock, PresetName

#: The faulty experiments: this preset, this long, the fault this far in.
PRESET = PresetName.COMBINED
DURATION_S = 10.0
ONSET_S = 5.0
#: ``(fault kind, clock)``: a sensor fault, an actuator fault on each side of the cascade
#: (the clutch's and the line pressure's), and a bus fault.
FAULTS: tuple[tuple[str, Clock], ...] = (
    ("offset", Clock.LOCKSTEP),
    ("leak", Clock.LOCKSTEP),
    ("pump_wear", Clock.LOCKSTEP),
    ("drop", Clock.REALTIME),
)
#: Longest wait for the observer's ready report (s): it loads and compiles the models.
OBSERVER_READY_S = 60.0
CLASS_NAMES = {code: str(c) for c, code in CLASS_CODES.items() if c is not None}


@dataclass
class DiagnosisStage:
    """The stage's calibration and one row per faulty experiment."""

    calibration: Calibration
    calibration_path: Path
    rows: list[dict[str, Any]] = field(default_factory=list)

    def table(self) -> str:
        """The rows as a markdown table."""
        lines = [
            "| fault | magnitude | class | clock | detected within 0.5 s | delay (s) | isolated as "
            "| alarms before onset | alarms live / offline | log |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for row in self.rows:
            delay = "-" if row["delay_s"] is None else f"{row['delay_s']:.2f}"
            lines.append(
                f"| {row['kind']} | {row['magnitude']:g} | {row['class']} | {row['clock']} | "
                f"{'yes' if row['detected'] else 'no'} | {delay} | {row['isolated']} | "
                f"{row['early_alarms']} | {row['live_alarms']} / {row['offline_alarms']}"
                f"{'' if row['live_equals_offline'] else ' (differ)'} | `{row['log']}` |"
            )
        return "\n".join(lines)


def live_alarms(path: Path, codec: Codec) -> list[tuple[int, str]]:
    """``(Step_Tick, class)`` of each alarm the live observer raised, from the ``OBS_Fault``
    frames recorded in the log at ``path``."""
    fault_id = codec.frame_id(OBS_FAULT)
    out: list[tuple[int, str]] = []
    before = 0
    for msg in read_frames(path):
        if msg.arbitration_id != fault_id:
            continue
        try:
            signals = codec.decode(msg).signals
        except E2EError:
            continue  # the observer's frames are checked like any other; a bad one is no alarm
        detected = int(signals["Fault_Detected"])
        if detected and not before:
            out.append((int(signals["Step_Tick"]), CLASS_NAMES[int(signals["Fault_Class"])]))
        before = detected
    return out


def calibrate_demo(models_dir: Path, healthy_logs: Sequence[Path]) -> Calibration:
    """Fit the detector on ``healthy_logs`` with the models of ``models_dir`` and write it
    there as ``diagnosis.npz``."""
    loaded = load_observer(models_dir, calibration=False)
    calibration = calibrate_frames(
        ((path.name, list(read_frames(path))) for path in healthy_logs),
        loaded.model,
        model_sha256=loaded.fingerprint,
    )
    calibration.save(models_dir / CALIBRATION_FILE)
    return calibration


def run_diagnosis_stage(
    models_dir: Path,
    healthy_logs: Sequence[Path],
    out_dir: Path,
    bus_args: Sequence[str],
    seed: int = 0,
    progress: bool | None = None,
    say: Callable[[str], None] = lambda line: None,
) -> DiagnosisStage:
    """Calibrate on ``healthy_logs``, run the faulty experiments into ``out_dir`` with
    ``rig observe`` live, and score them (see the module docstring)."""
    calibration = calibrate_demo(models_dir, healthy_logs)
    say(
        f"      calibrated on {calibration.training_hours * 3600:.0f} s of healthy traffic: "
        f"{calibration.threshold_text()} "
        f"(stated false-alarm rate {calibration.target_per_hour:.3g} per hour)"
    )
    stage = DiagnosisStage(calibration, models_dir / CALIBRATION_FILE)
    records = []
    with Supervisor(ready_timeout=OBSERVER_READY_S) as supervisor:
        observer = supervisor.start_rig(
            "rig observe (diagnosis)", ["observe", *bus_args, "--models", str(models_dir)]
        )
        for index, (kind, clock) in enumerate(FAULTS):
            plan = [FaultExperiment(str(PRESET), (FaultSpec(kind, onset=ONSET_S),))]
            records += run_campaign(
                CampaignConfig(
                    out_dir=out_dir / f"{index:02d}-{kind}",
                    clock=clock,
                    bus_args=bus_args,
                    seed=seed + index,
                    progress=progress,
                    durations={str(PRESET): DURATION_S},
                    fault_plan=plan,
                ),
                report=lambda line: say("      " + line.removeprefix("rig campaign: ")),
            )
            supervisor.check_alive()
        code = supervisor.stop(observer)
        if code != 0:
            raise ExperimentError(f"rig observe exited with code {code}: {observer.last_words()}")
    codec = Codec()
    for (kind, clock), record in zip(FAULTS, records, strict=True):
        (truth,) = read_sidecar(record.log_path)["faults"]
        diagnosis = evaluate_log(record.log_path, models_dir)
        offline = [(int(a["step_tick"]), str(a["class"])) for a in diagnosis.run.alarm_records()]
        live = live_alarms(record.log_path, codec)
        if clock == Clock.LOCKSTEP and live != offline:
            raise ExperimentError(
                f"{record.log_path}: the live observer's OBS_Fault alarms {live[:5]} differ from "
                f"rig observe --log's {offline[:5]}"
            )
        trial = score(diagnosis, {**truth, "onset_tick": truth["onset_step"]}, record.preset)
        stage.rows.append(
            {
                "kind": kind,
                "magnitude": trial.magnitude,
                "class": trial.fault_class,
                "clock": str(clock),
                "detected": trial.detected,
                "delay_s": trial.delay_s,
                "isolated": trial.isolated,
                "early_alarms": trial.early_alarms,
                "live_alarms": len(live),
                "offline_alarms": len(offline),
                "live_equals_offline": live == offline,
                "log": str(record.log_path.relative_to(out_dir.parent)),
                "horizon_s": HORIZON_S,
            }
        )
    return stage
