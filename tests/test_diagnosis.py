"""The diagnosis: calibration, no alarm on healthy traffic, detection and isolation of faults,
the same alarms from a recorded log as from its frames, and the campaign's fault plan."""

from __future__ import annotations

from pathlib import Path

import pytest

import rig
from rig.campaign.faultplan import load_fault_plan
from rig.diagnosis import Calibration, Detector, diagnose_frames, evaluate_log, lockstep_frames
from rig.diagnosis.evaluate import calibrate_frames
from rig.diagnosis.report import DiagnosisReport, score
from rig.errors import ConfigError
from rig.faults import FaultClass, FaultSpec
from rig.logio.sidecar import write_sidecar
from rig.logio.writers import open_writer
from rig.observer.models import load_observer_model
from rig.profiles import build_profile
from rig.vocab import Clock

MODELS = Path(rig.__file__).parent / "models"


@pytest.fixture(scope="module")
def model():
    return load_observer_model(MODELS)


@pytest.fixture(scope="module")
def profile():
    return build_profile("apc-step", duration=12.0)


@pytest.fixture(scope="module")
def calibration(model, profile) -> Calibration:
    healthy = [(f"seed{s}", lockstep_frames(profile, seed=s)[0]) for s in range(3)]
    return calibrate_frames(healthy, model)


def write_log(path: Path, frames, meta: dict | None = None) -> Path:
    with open_writer(path) as writer:
        for msg in frames:
            writer.on_message_received(msg)
    write_sidecar(path, meta or {})
    return path


def test_calibration_round_trip_and_bad_files(calibration, tmp_path):
    path = calibration.save(tmp_path / "cal.json")
    loaded = Calibration.load(path)
    assert loaded == calibration and loaded.training_hours > 0
    assert loaded.target_per_hour == pytest.approx(1.0 / loaded.training_hours)
    (tmp_path / "bad.json").write_text('{"edges": [1]}')
    with pytest.raises(ConfigError, match=r"bad\.json: not a diagnosis calibration"):
        Calibration.load(tmp_path / "bad.json")
    with pytest.raises(ConfigError, match="cannot read"):
        Calibration.load(tmp_path / "missing.json")


def test_healthy_log_raises_no_alarm(model, profile, calibration, tmp_path):
    frames, _ = lockstep_frames(profile, seed=11)
    log = write_log(tmp_path / "healthy.log", frames)
    diagnosis = evaluate_log(log, MODELS, calibration)
    assert diagnosis.alarms == []
    assert diagnosis.run.sim_valid.sum() > 1000 and (diagnosis.fault_class == 0).all()


@pytest.mark.parametrize(
    ("spec", "expected"),
    [
        (FaultSpec("dropout", onset=6.0), None),
        (FaultSpec("drop", onset=6.0, magnitude=0.3), FaultClass.BUS),
        (FaultSpec("corrupt", onset=6.0, magnitude=0.3), FaultClass.BUS),
        (FaultSpec("repeat", onset=6.0, magnitude=0.3), FaultClass.BUS),
        (FaultSpec("sol_open", onset=6.0), None),
    ],
)
def test_faulty_log_alarms_within_half_a_second_and_the_log_gives_the_frames_alarms(
    model, profile, calibration, tmp_path, spec, expected
):
    frames, records = lockstep_frames(profile, [spec], seed=4)
    log = write_log(tmp_path / "faulty.log", frames, {"faults": records})
    from_log = evaluate_log(log, MODELS, calibration)
    from_frames = diagnose_frames(frames, model, calibration)
    assert from_log.alarms == from_frames.alarms
    trial = score(from_log, records[0], "apc-step")
    assert trial.detected and trial.delay_s is not None and trial.delay_s <= 0.5
    assert trial.early_alarms == 0
    if expected is not None:
        assert trial.isolated == str(expected)
    if expected is FaultClass.BUS:  # bus faults are never reported as plant faults
        assert {str(a.fault_class) for a in from_log.alarms} == {"bus"}
    else:
        assert trial.isolated in ("sensor", "actuator")


def test_detector_reports_bus_events_as_bus_faults_and_resets_on_invalid(calibration):
    detector = Detector(calibration)
    assert detector.update(0.0, 0.0, (1.0, 40.0)) is None
    alarm = detector.update(5.0, 5.0, (1.0, 40.0), bus_events=1)
    assert alarm is not None and alarm.fault_class is FaultClass.BUS and alarm.new
    assert detector.update(9.0, 9.0, (1.0, 40.0)).fault_class is FaultClass.BUS
    assert detector.update(None, None, (1.0, 40.0)).fault_class is FaultClass.BUS
    assert len(detector.alarms) == 1
    signals = alarm.signals(step_tick=7)
    assert signals["Fault_Detected"] == 1 and signals["Fault_Class"] == 3


def test_report_tables_count_detections_and_confusion():
    report = DiagnosisReport(healthy_hours=2.0, false_alarms=1)
    assert report.false_alarms_per_hour == 0.5
    assert "0.50 per hour" in report.markdown()


def test_fault_plan_parses_and_refuses_bad_plans(tmp_path):
    plan = tmp_path / "plan.toml"
    plan.write_text(
        '[[experiment]]\npreset = "combined"\nfaults = ["leak:onset=10,magnitude=2"]\n'
        '[[experiment]]\npreset = "apc-step"\nfaults = []\nrepeat = 2\n'
    )
    experiments = load_fault_plan(plan)
    names = [e.name for e in experiments]
    assert names == ["combined-leak", "apc-step-healthy", "apc-step-healthy"]
    assert experiments[0].faults[0].value == 2.0
    for text, message in (
        ('[[experiment]]\npreset = "nope"\n', "preset 'nope' unknown"),
        ('[[experiment]]\npreset = "combined"\nfaults = ["drop"]\n', "use --clock realtime"),
        ('[[experiment]]\npreset = "combined"\nfaults = ["leak:x=1"]\n', "experiment 1"),
        ("x = 1\n", "needs \\[\\[experiment\\]\\]"),
    ):
        plan.write_text(text)
        with pytest.raises(ConfigError, match=message):
            load_fault_plan(plan)
    plan.write_text('[[experiment]]\npreset = "combined"\nfaults = ["drop"]\n')
    assert load_fault_plan(plan, Clock.REALTIME)[0].faults[0].kind == "drop"
