"""The diagnosis: calibration, no alarm on healthy traffic, detection and isolation of faults,
the same alarms from a recorded log as from its frames, and the campaign's fault plan."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

import rig
from rig.campaign.faultplan import load_fault_plan
from rig.diagnosis import (
    Calibration,
    Detector,
    calibrate,
    diagnose_frames,
    evaluate_log,
    experiment_frames,
)
from rig.diagnosis.detector import ACTIVITY_EDGES, step_bins
from rig.diagnosis.evaluate import calibrate_frames
from rig.diagnosis.report import DiagnosisReport, score
from rig.errors import ConfigError, ModelFileError
from rig.faults import FaultClass, FaultSpec
from rig.ident import CombinedModel, DelayStructure, NarxModel, Normalisation, save_model
from rig.logio.sidecar import write_sidecar
from rig.logio.writers import open_writer
from rig.observer.models import load_observer_model
from rig.profiles import build_profile
from rig.vocab import STEP_S, Clock

MODELS = Path(rig.__file__).parent / "models"


def narx(seed: int) -> NarxModel:
    rng = np.random.default_rng(seed)
    structure = DelayStructure(2, 2, 1, 1)
    norm = Normalisation(np.array([50.0]), np.array([20.0]), 3.0, 2.0)
    w1 = rng.normal(0, 0.3, (3, structure.d))
    return NarxModel(structure, norm, STEP_S, w1, rng.normal(0, 0.1, 3), rng.normal(0, 0.5, 3), 0)


@pytest.fixture(scope="module")
def model():
    return load_observer_model(MODELS)


@pytest.fixture(scope="module")
def profile():
    return build_profile("apc-step", duration=12.0)


@pytest.fixture(scope="module")
def calibration(model, profile) -> Calibration:
    healthy = [(f"seed{s}", experiment_frames(profile, seed=s)[0]) for s in range(3)]
    return calibrate_frames(healthy, model)


def write_log(path: Path, frames, meta: dict | None = None) -> Path:
    with open_writer(path) as writer:
        for msg in frames:
            writer.on_message_received(msg)
    write_sidecar(path, meta or {})
    return path


def test_calibration_round_trip_and_bad_files(calibration, tmp_path):
    calibration.model_sha256 = "0" * 64
    path = calibration.save(tmp_path / "diagnosis.npz")
    loaded = Calibration.load(path)
    assert loaded == calibration and loaded.training_hours > 0
    assert loaded.target_per_hour == pytest.approx(1.0 / loaded.training_hours)
    (tmp_path / "bad.npz").write_text('{"edges": [1]}')
    with pytest.raises(ModelFileError, match=r"bad\.npz: not a readable model file"):
        Calibration.load(tmp_path / "bad.npz")
    with pytest.raises(ModelFileError, match="not found"):
        Calibration.load(tmp_path / "missing.npz")
    save_model(CombinedModel(narx(1), narx(2)), tmp_path / "combined.npz")
    with pytest.raises(ModelFileError, match=r"combined\.npz: a combined model file, not a diag"):
        Calibration.load(tmp_path / "combined.npz")


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"h1": math.inf}, "field h1: must be finite"),
        ({"h2": -1.0}, "field h2: must be positive"),
        ({"w1": 0}, "field w1: must be in 1..10000"),
        ({"edges": [2.0, 1.0]}, "field edges: must be strictly increasing"),
        ({"model_sha256": "x"}, "field model_sha256: must be the sha256"),
        ({"sources": [1]}, "field sources: must be a list"),
    ],
)
def test_a_calibration_with_a_bad_field_is_refused_naming_the_file_and_field(
    calibration, tmp_path, change, field
):
    bad = dataclasses.replace(calibration, **{"model_sha256": "0" * 64, **change})
    if "edges" in change:  # the arrays keep their size: only the field is wrong
        bad = dataclasses.replace(bad, temp_edges=list(calibration.temp_edges[:2]))
        bins = (len(bad.edges) + 1) * (len(bad.temp_edges) + 1)
        bad = dataclasses.replace(
            bad, mean1=[0.0] * bins, std1=[1.0] * bins, mean2=[0.0] * bins, std2=[1.0] * bins
        )
    path = bad.save(tmp_path / "diagnosis.npz")
    with pytest.raises(ModelFileError, match=f"{path}: {field}"):
        Calibration.load(path)


def test_healthy_log_raises_no_alarm(model, profile, calibration, tmp_path):
    frames, _ = experiment_frames(profile, seed=11)
    log = write_log(tmp_path / "healthy.log", frames)
    diagnosis = evaluate_log(log, MODELS, calibration)
    assert diagnosis.alarms == []
    assert diagnosis.run.sim_valid.sum() > 1000 and (diagnosis.fault_class == 0).all()


@pytest.mark.parametrize(
    ("spec", "expected"),
    [
        (FaultSpec("dropout", onset=6.0), FaultClass.SENSOR),
        (FaultSpec("stuck", onset=6.0), FaultClass.SENSOR),
        (FaultSpec("drop", onset=6.0, magnitude=0.3), FaultClass.BUS),
        (FaultSpec("corrupt", onset=6.0, magnitude=0.3), FaultClass.BUS),
        (FaultSpec("repeat", onset=6.0, magnitude=0.3), FaultClass.BUS),
        (FaultSpec("sol_open", onset=6.0), None),
        (FaultSpec("pump_wear", onset=6.0), FaultClass.ACTUATOR),
    ],
)
def test_faulty_log_alarms_within_half_a_second_and_the_log_gives_the_frames_alarms(
    model, profile, calibration, tmp_path, spec, expected
):
    frames, records = experiment_frames(profile, [spec], seed=4)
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


def test_the_calibration_from_noisy_healthy_traffic_checks_for_a_frozen_measurement(calibration):
    from rig.diagnosis.detector import FROZEN_MIN

    assert calibration.frozen_steps == FROZEN_MIN
    assert calibration.line_test and math.isfinite(calibration.h3)


def test_a_delayed_pressure_frame_is_a_late_bus_event_in_realtime(model, profile, calibration):
    from rig.observer import observe_frames

    healthy, _ = experiment_frames(profile, seed=11, clock=Clock.REALTIME)
    run = observe_frames(healthy, model, calibration=calibration)
    assert run.stats.late == 0 and run.alarms == [] and run.sim_valid.sum() > 1000
    spec = FaultSpec("delay", onset=6.0, magnitude=3)
    frames, records = experiment_frames(profile, [spec], seed=11, clock=Clock.REALTIME)
    delayed = diagnose_frames(frames, model, calibration)
    assert delayed.run.stats.late > 0 and delayed.run.stats.gaps == 0
    trial = score(delayed, records[0], "apc-step realtime")
    assert trial.detected and trial.delay_s is not None and trial.delay_s <= 0.5
    assert {str(a.fault_class) for a in delayed.alarms} == {"bus"}
    lockstep, _ = experiment_frames(profile, [spec], seed=11)
    assert observe_frames(lockstep, model, calibration=calibration).stats.late == 0


def test_a_dropped_frame_in_realtime_is_a_gap_not_a_late_frame(model, profile, calibration):
    from rig.observer import observe_frames

    spec = FaultSpec("drop", onset=6.0, magnitude=0.5)
    frames, _ = experiment_frames(profile, [spec], seed=4, clock=Clock.REALTIME)
    run = observe_frames(frames, model, calibration=calibration)
    assert run.stats.gaps > 0 and run.stats.late == 0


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


def test_a_restarted_tcu_is_a_new_run_for_the_detector_not_a_bus_fault(model, calibration):
    """Two experiments on one live observer (a new TCU each: counters, Plant_Time and
    Step_Tick start again) give the second the alarms of a fresh observer on it."""
    from rig.observer import observe_frames

    profile = build_profile("apc-step", duration=6.0)
    first, _ = experiment_frames(profile, seed=1)
    second, _ = experiment_frames(profile, [FaultSpec("dropout", onset=3.0)], seed=2)
    for msg in second:  # a second later on the bus
        msg.timestamp += first[-1].timestamp + 1.0
    alone = observe_frames(second, model, calibration=calibration)
    both = observe_frames(first + second, model, calibration=calibration)
    n = len(alone.step_tick)
    assert alone.alarms and both.stats.rejected_total == 0 and both.stats.counter_skips == 0
    assert both.fault_class[-n:].tolist() == alone.fault_class.tolist()
    assert [r["step_tick"] for r in both.alarm_records()] == [
        r["step_tick"] for r in alone.alarm_records()
    ]


def test_the_calibration_of_a_temperature_schedule_names_every_band(calibration, tmp_path):
    from rig.observer.models import band_dir_name, load_observer

    for i, temp in enumerate((20.0, 60.0)):
        band = tmp_path / band_dir_name(temp)
        save_model(CombinedModel(narx(i), narx(i + 5)), band / "combined.npz")
    fingerprint = load_observer(tmp_path, calibration=False).fingerprint
    dataclasses.replace(calibration, model_sha256=fingerprint).save(tmp_path / "diagnosis.npz")
    loaded = load_observer(tmp_path)
    assert loaded.calibration is not None and loaded.calibration.model_sha256 == fingerprint
    save_model(CombinedModel(narx(7), narx(8)), tmp_path / band_dir_name(60.0) / "combined.npz")
    with pytest.raises(ModelFileError, match="field model_sha256: calibrated for other models"):
        load_observer(tmp_path)
    assert load_observer(tmp_path, calibration=False).calibration is None


def test_evaluate_log_with_a_calibration_file_checks_it_was_made_for_the_models(
    model, profile, calibration, tmp_path
):
    from rig.observer.models import load_observer

    frames, _ = experiment_frames(profile, seed=11)
    log = write_log(tmp_path / "healthy.log", frames)
    fingerprint = load_observer(MODELS, calibration=False).fingerprint
    good = dataclasses.replace(calibration, model_sha256=fingerprint).save(tmp_path / "good.npz")
    assert evaluate_log(log, MODELS, good).alarms == []
    stale = dataclasses.replace(calibration, model_sha256="a" * 64).save(tmp_path / "stale.npz")
    with pytest.raises(ModelFileError, match=r"stale\.npz: field model_sha256: calibrated for"):
        evaluate_log(log, MODELS, stale)


def flat_calibration(**change) -> Calibration:
    """Two pressure bins (edge 1 bar) by two oil bins (edge 50 C), unit statistics."""
    bins = 4
    values = {
        "edges": [1.0],
        "temp_edges": [50.0],
        "mean1": [0.0] * bins,
        "std1": [1.0] * bins,
        "mean2": [0.0] * bins,
        "std2": [1.0] * bins,
        "h1": 1e9,
        "h2": 4.0,
        "w1": 2,
        "w2": 5,
        "training_hours": 1.0,
        "target_per_hour": 1.0,
        "model_sha256": "0" * 64,
    }
    return Calibration(**{**values, **change})


def run(detector: Detector, free_run: list[float], pressure: float) -> list:
    return [detector.update(0.0, r, (pressure, 40.0)) for r in free_run]


def test_each_bin_has_its_own_threshold():
    cal = flat_calibration(h1_bin=[1e9] * 4, h2_bin=[1.0, 4.0, 1.0, 4.0])
    assert any(run(Detector(cal), [2.0] * 20, pressure=0.5))  # bin 0: 2 > 1
    assert not any(run(Detector(cal), [2.0] * 20, pressure=3.0))  # bin 1: 2 < 4
    assert not any(run(Detector(flat_calibration()), [2.0] * 20, pressure=0.5))  # global 4


def test_calibration_gives_a_quiet_bin_a_lower_threshold():
    """Same variance in both bins (the normalisation equalises it), but the residual at 3 bar
    is slow (autocorrelated), so its window means reach further."""
    rng = np.random.default_rng(0)
    n = 20_000
    pressure = np.where(np.arange(n) < n // 2, 0.25, 3.0)  # 10,000 steps at each
    slow = np.convolve(rng.normal(size=n), np.ones(50) / np.sqrt(50), mode="same")
    free_run = np.where(pressure > 1.0, slow, rng.normal(size=n))
    oil = np.full(n, 40.0)
    cal = calibrate(
        [(0.01 * rng.normal(size=n), free_run, pressure, oil)], activity=(), per_bin=True
    )
    runs = [(np.zeros(n), free_run, pressure, oil)]
    bins = step_bins(cal, runs)[0]
    quiet, hot = bins[n // 4], bins[-1]
    assert cal.h2 == pytest.approx(max(cal.h2_bin)) == pytest.approx(cal.h2_bin[hot])
    assert cal.h2_bin[quiet] < 0.6 * cal.h2_bin[hot]
    others = [h for b, h in enumerate(cal.h2_bin) if b not in (quiet, hot)]
    assert others == [cal.h2] * (cal.bins - 2)  # bins without data: the global threshold


def test_the_baseline_window_ignores_a_constant_bias_but_not_a_step():
    biased = [3.0] * 200
    assert any(run(Detector(flat_calibration(h2=1.0)), biased, pressure=0.5))
    relative = flat_calibration(w0=20, h2=1.0)
    assert not any(run(Detector(relative), biased, pressure=0.5))
    alarms = run(Detector(relative), [0.0] * 100 + [3.0] * 20, pressure=0.5)
    assert not any(alarms[:100]) and any(alarms[100:])


def test_a_version_1_calibration_file_loads_with_global_thresholds(tmp_path, monkeypatch):
    from rig.diagnosis import calfile

    cal = flat_calibration(w0=7, h1_bin=[1.0] * 4, h2_bin=[2.0] * 4)
    family = calfile.CalibrationFamily
    header, arrays = family.header, family.arrays
    monkeypatch.setattr(
        family,
        "header",
        lambda self, m: {
            k: v for k, v in header(self, m).items() if k not in ("version", "w0", "activity_edges")
        },
    )
    monkeypatch.setattr(
        family,
        "arrays",
        lambda self, m: {k: v for k, v in arrays(self, m).items() if not k.endswith("_bin")},
    )
    path = cal.save(tmp_path / "v1.npz")
    monkeypatch.undo()
    old = Calibration.load(path)
    assert old.w0 == 0 and old.h1_bin == [] and old.thresholds() == ([1e9] * 4, [4.0] * 4)
    assert old.activity_edges == [] and old.frozen_steps == 0
    assert Calibration.load(cal.save(tmp_path / "v3.npz")) == cal


def line_calibration(**change) -> Calibration:
    """:func:`flat_calibration` with a line-pressure test: ``P_Line[k] = P_Line[k-1]``
    (orders 1, 1), unit statistics, threshold 0.5 bar over a 5-step window."""
    line = {
        "line_na": 1,
        "line_nb": 1,
        "line_theta": [1.0, 0.0, 0.0, 0.0] * 2,
        "mean3": [0.0] * 4,
        "std3": [1.0] * 4,
        "h3": 0.5,
    }
    return flat_calibration(**{**line, **change})


def test_a_line_pressure_step_is_an_actuator_fault_and_a_p_eff_step_is_not():
    detector = Detector(line_calibration())
    line = [8.0] * 20 + [5.0] * 10
    alarms = [
        detector.update(0.0, 0.0, (3.0, 40.0), measured=3.0 + 0.01 * k, line=(p, 20.0, 50.0))
        for k, p in enumerate(line)
    ]
    assert all(a is None for a in alarms[:20])
    raised = [a for a in alarms if a is not None]
    assert raised and raised[0].fault_class is FaultClass.ACTUATOR and raised[0].step == 20
    assert raised[0].g3 == pytest.approx(3.0 / 5)
    detector = Detector(line_calibration())
    assert all(
        detector.update(0.0, 0.0, (3.0, 40.0), line=(math.nan, 20.0, 50.0)) is None
        for _ in range(30)
    ), "without P_Line the line test stays quiet"


def test_the_line_test_restarts_quietly_without_p_line_and_after_an_overflow():
    detector = Detector(line_calibration())
    for k in range(22):
        detector.update(0.0, 0.0, (3.0, 40.0), line=(8.0 if k < 20 else 5.0, 20.0, 50.0))
    assert detector.g3 > 0
    detector.update(0.0, 0.0, (3.0, 40.0), line=(math.nan, 20.0, 50.0))
    assert detector.g3 == 0 and detector.levels[2] == 0
    extreme = Detector(line_calibration(std3=[1e-320] * 4))
    alarms = [extreme.update(0.0, 0.0, (3.0, 40.0), line=(8.0 + k, 20.0, 50.0)) for k in range(30)]
    assert alarms == [None] * 30 and extreme.levels == (0.0, 0.0, 0.0)


def test_line_orders_and_arrays_that_do_not_fit_are_refused():
    n = 500
    r = np.zeros(n)
    line = np.linspace(6, 8, n)
    runs = [(r, r, np.full(n, 3.0), np.full(n, 40.0), r, line, np.full(n, 20.0), line)]
    for orders in ((3, 0), (17, 3), (-1, 2)):
        with pytest.raises(ConfigError, match=r"line-pressure test orders"):
            calibrate(runs, activity=(), line_orders=orders)
    with pytest.raises(ConfigError, match=r"line_theta has 8 values, orders \(4, 4\) need 26"):
        Detector(line_calibration(line_na=4, line_nb=4))
    unmeasured = [(*run[:5], np.full(n, np.nan), *run[6:]) for run in runs]
    assert not calibrate(unmeasured, activity=()).line_test  # no P_Line to fit: off


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"std3": [1e-12] * 4}, "field array std3: standard deviations must be at least"),
        ({"line_theta": [1e7, 0.0, 0.0, 0.0] * 2}, "field array line_theta: values must be"),
    ],
)
def test_a_line_test_with_extreme_values_is_refused(tmp_path, change, message):
    path = line_calibration(**change).save(tmp_path / "x.npz")
    with pytest.raises(ModelFileError, match=rf"x\.npz: {message}"):
        Calibration.load(path)


def test_the_line_test_in_the_kernel_is_the_fitted_parity_equation():
    """The detector's ``g3`` is the window mean of the residuals :func:`fit_line` computes."""
    from rig.diagnosis.detector import LINE_ORDERS, W2, fit_line

    rng = np.random.default_rng(3)
    n = 3000
    pcsv, sol = rng.uniform(10, 30, n), rng.uniform(20, 100, n)
    p_line = np.zeros(n)
    for k in range(1, n):
        p_line[k] = 0.9 * p_line[k - 1] + 0.01 * (40 - pcsv[k]) + rng.normal(0, 0.02)
    invalid = np.zeros(n, dtype=bool)
    invalid[1500:1510] = True  # the history restarts after them
    r = np.where(invalid, np.nan, 0.0)
    runs = [(r, r, np.full(n, 3.0), np.full(n, 40.0), p_line, p_line, pcsv, sol)]
    cal = calibrate(runs, activity=())
    assert cal.line_test and len(cal.line_theta) == (len(cal.temp_edges) + 1) * (3 + 2 * 3 + 1)
    residual = fit_line(runs, [~invalid], *LINE_ORDERS)[1][0]
    detector = Detector(cal)
    bins = step_bins(cal, runs)[0]
    for k in range(n):
        ok = not invalid[k]
        detector.update(
            0.0 if ok else None, 0.0 if ok else None, (3.0, 40.0), line=(p_line[k], pcsv[k], sol[k])
        )
        window = residual[k - W2 + 1 : k + 1]
        if k >= W2 and np.isfinite(window).all():
            b = bins[k]
            z = (window - cal.mean3[b]) / cal.std3[b]
            assert detector.g3 == pytest.approx(abs(z.mean()), rel=1e-9, abs=1e-12)
    assert np.isnan(residual[1510 : 1510 + 3]).all() and np.isfinite(residual[1513])


def test_a_version_3_calibration_file_loads_without_the_line_test(tmp_path, monkeypatch):
    from rig.diagnosis import calfile

    cal = line_calibration()
    family = calfile.CalibrationFamily
    header, arrays = family.header, family.arrays
    monkeypatch.setattr(
        family,
        "header",
        lambda self, m: {
            **{k: v for k, v in header(self, m).items() if not k.startswith(("line_", "h3"))},
            "version": 3,
        },
    )
    monkeypatch.setattr(
        family,
        "arrays",
        lambda self, m: {k: v for k, v in arrays(self, m).items() if k in calfile.ARRAYS},
    )
    path = cal.save(tmp_path / "v3.npz")
    monkeypatch.undo()
    old = Calibration.load(path)
    assert not old.line_test and old == flat_calibration()
    assert Calibration.load(cal.save(tmp_path / "v4.npz")) == cal


def test_a_version_2_calibration_file_loads_without_the_frozen_check(tmp_path, monkeypatch):
    from rig.diagnosis import calfile

    cal = flat_calibration(frozen_steps=12)
    family = calfile.CalibrationFamily
    header = family.header
    monkeypatch.setattr(
        family,
        "header",
        lambda self, m: {
            **{k: v for k, v in header(self, m).items() if k != "frozen_steps"},
            "version": 2,
        },
    )
    path = cal.save(tmp_path / "v2.npz")
    monkeypatch.undo()
    assert Calibration.load(path) == dataclasses.replace(cal, frozen_steps=0)
    assert Calibration.load(cal.save(tmp_path / "v3.npz")).frozen_steps == 12


def measured_run(detector: Detector, measured) -> list:
    """Healthy residuals, so only the measurement itself can raise an alarm."""
    return [detector.update(0.0, 0.0, (3.0, 40.0), 0, float(m)) for m in measured]


def test_a_frozen_measurement_is_a_sensor_fault_and_a_moving_one_is_not():
    rng = np.random.default_rng(3)
    noisy = np.round(3.0 + 0.02 * rng.standard_normal(300), 3)  # 1 mbar steps, as decoded
    frozen = np.concatenate([noisy[:100], np.full(100, noisy[99]), noisy[200:]])
    cal = flat_calibration(frozen_steps=12)
    assert not any(measured_run(Detector(cal), noisy))
    alarms = measured_run(Detector(cal), frozen)
    raised = [i for i, a in enumerate(alarms) if a is not None]
    # the held value starts at 99: the 12th identical value in a row is at step 110
    assert raised[0] == 110 and raised[-1] == 199
    first = alarms[110]
    assert first.new and first.fault_class is FaultClass.SENSOR and first.onset_step == 99
    assert not any(measured_run(Detector(flat_calibration()), frozen))  # frozen_steps 0: off


def test_a_frozen_measurement_is_found_while_the_model_is_invalid_too():
    detector = Detector(flat_calibration(frozen_steps=10))
    alarms = [detector.update(None, None, (0.0, 40.0), 0, 0.0) for _ in range(12)]
    assert alarms[8] is None and alarms[9] is not None
    assert alarms[9].fault_class is FaultClass.SENSOR


def test_a_bus_event_breaks_a_run_of_identical_values():
    detector = Detector(flat_calibration(frozen_steps=10))
    assert detector.update(0.0, 0.0, (3.0, 40.0), 0, 1.0) is None
    assert detector.update(0.0, 0.0, (3.0, 40.0), 1, 1.0).fault_class is FaultClass.BUS


def test_the_frozen_check_is_calibrated_on_the_healthy_measurements():
    from rig.diagnosis.detector import FROZEN_MIN, frozen_limit, longest_repeat

    assert longest_repeat(np.array([1.0, 1.0, 2.0, 2.0, 2.0, 1.0])) == 3
    assert longest_repeat(np.array([np.nan, np.nan])) == 1 and longest_repeat(np.array([])) == 0
    rng = np.random.default_rng(0)
    noisy = np.round(2.0 + 0.02 * rng.standard_normal(100_000), 3)
    assert frozen_limit([noisy]) == FROZEN_MIN  # longest healthy run: a few steps
    held = np.concatenate([noisy, np.full(7, 2.5), noisy])
    assert frozen_limit([held]) == 14  # twice the longest
    assert frozen_limit([np.full(1000, 2.5)]) == 0  # noise-free: off
    assert frozen_limit([]) == 0
    n = 2000
    runs = [(np.zeros(n), np.zeros(n), np.full(n, 3.0), np.full(n, 40.0), noisy[:n])]
    assert calibrate(runs, activity=()).frozen_steps == FROZEN_MIN
    assert calibrate([r[:4] for r in runs], activity=()).frozen_steps == 0  # no measurements


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"version": 5}, "field version: must be in 1..4"),
        ({"line_na": 99}, "field line_na: must be in 0..16"),
        ({"w0": -1}, "field w0: must be in 0.."),
        ({"frozen_steps": -1}, "field frozen_steps: must be in 0.."),
        ({"frozen_steps": 2.5}, "field frozen_steps: must be"),
        ({"per_bin": 1}, "field per_bin: must be true or false"),
        ({"activity_edges": [0.1, 0.1]}, "field activity_edges: must be strictly increasing"),
    ],
)
def test_a_bad_version_or_baseline_window_is_refused(tmp_path, monkeypatch, change, field):
    from rig.diagnosis import calfile

    family = calfile.CalibrationFamily
    header = family.header
    monkeypatch.setattr(family, "header", lambda self, m: {**header(self, m), **change})
    path = flat_calibration().save(tmp_path / "bad.npz")
    monkeypatch.undo()
    with pytest.raises(ModelFileError, match=f"{path}: {field}"):
        Calibration.load(path)


def test_a_non_positive_bin_threshold_is_refused(tmp_path):
    path = flat_calibration(h1_bin=[1.0] * 4, h2_bin=[1.0, 0.0, 1.0, 1.0]).save(tmp_path / "x.npz")
    with pytest.raises(ModelFileError, match=r"x\.npz: field array h2_bin: thresholds must be"):
        Calibration.load(path)


def test_a_transient_of_the_model_pressure_is_binned_apart_and_held():
    """Activity edge 0.01 bar per step: a ramp of 0.005 bar per step is quiet, of 0.02 is a
    transient, and the transient's bin holds while its peak decays."""
    cal = flat_calibration(
        activity_edges=[0.01], mean1=[0.0] * 8, std1=[1.0] * 8, mean2=[0.0] * 8, std2=[1.0] * 8
    )
    detector = Detector(cal)
    bins = []
    pressure = 0.0
    for rate in [0.005] * 20 + [0.02] * 5 + [0.0] * 40:
        pressure += rate
        detector.update(0.0, 0.0, (pressure, 40.0))
        bins.append(detector.bin)
    assert set(bins[:20]) == {0}  # quiet, below 1 bar and 50 C
    assert set(bins[20:25]) == {4}  # the transient's bin, same pressure and oil bin
    assert bins[25 + 15] == 4 and bins[-1] == 0  # held while 0.02 decays to 0.01, then quiet


def test_calibration_with_activity_gives_transients_their_own_threshold():
    rng = np.random.default_rng(1)
    n = 40_000
    k = np.arange(n)
    transient = (k // 2000) % 2 == 1
    pressure = 1.0 + np.where(transient, 0.5 * np.sin(k / 3.0), 0.0)  # the model's pressure
    slow = np.convolve(rng.normal(size=n), np.ones(50) / np.sqrt(50), mode="same")
    free_run = np.where(transient, 5.0 * slow, slow)  # the model errs most in transients
    oil = np.full(n, 40.0)
    runs = [(0.01 * rng.normal(size=n), free_run, pressure, oil)]
    with_activity, without = calibrate(runs), calibrate(runs, activity=())
    assert with_activity.bins == (len(ACTIVITY_EDGES) + 1) * without.bins
    quiet = step_bins(with_activity, runs)[0][(k % 2000 > 500) & ~transient]
    assert set(quiet) == {6}  # 1 bar, 40 C, quiet
    # without activity bins the quiet steps share bin 6 with the transients' larger errors
    assert with_activity.std2[6] < 0.5 * without.std2[6]
    offset = [(np.zeros(300), np.r_[slow[:150], slow[150:300] + 5.0], np.ones(300), oil[:300])]
    alarms = []
    for cal in (with_activity, without):
        detector = Detector(cal)
        alarms.append(
            any(detector.update(a, b, (c, d)) for a, b, c, d in zip(*offset[0], strict=True))
        )
    assert alarms == [True, False]  # a 5 bar offset in a quiet stretch


def test_per_activity_thresholds_give_the_quiet_level_its_own():
    """White residuals between transients, slow (autocorrelated) ones in them: the quiet
    level's window means stay smaller, so its threshold is lower; every pressure and oil bin
    of a level shares the level's threshold."""
    rng = np.random.default_rng(2)
    n = 40_000
    k = np.arange(n)
    transient = (k // 4000) % 2 == 1
    pressure = np.where(transient, 1.0 + 0.5 * np.sin(k / 3.0), np.where(k % 8000 < 2000, 1, 3))
    slow = np.convolve(rng.normal(size=n), np.ones(50) / np.sqrt(50), mode="same")
    free_run = np.where(transient, slow, rng.normal(size=n))
    runs = [(0.01 * rng.normal(size=n), free_run, pressure, np.full(n, 40.0))]
    cal = calibrate(runs)  # per activity level by default
    bins = step_bins(cal, runs)[0]
    quiet = {cal.h2_bin[b] for b in bins[(k % 2000 > 500) & ~transient]}
    assert len(quiet) == 1 and quiet.pop() < 0.6 * cal.h2  # two pressure bins, one threshold
    assert cal.h2_bin[bins[transient][-1]] == pytest.approx(cal.h2)
    assert calibrate(runs, per_activity=False).h2_bin == []  # global thresholds


def test_a_fault_is_observable_when_it_moves_a_pressure_by_more_than_the_bar():
    from rig.diagnosis.report import OBSERVABLE_BAR, observable

    healthy = {t: (3.0, 7.0) for t in range(100)}
    small = {t: (3.0 + 0.5 * OBSERVABLE_BAR, 7.0) for t in range(100)}
    late = {**healthy, 80: (3.0, 7.0 - 2 * OBSERVABLE_BAR)}  # 0.6 s after the onset at 20
    line = {**healthy, 60: (3.0, 7.0 - 2 * OBSERVABLE_BAR)}
    assert observable(small, healthy, 20) == observable(late, healthy, 20) == (False, False)
    assert observable(line, healthy, 20) == (False, True)
    flags = ((True, False), (False, True), (False, False), (None, None))
    report = DiagnosisReport(
        trials=[
            dataclasses.replace(score_stub("leak", 2.0), observable_eff=e, observable_line=li)
            for e, li in flags
        ]
    )
    (row,) = report.detection()
    assert row["observable"] == pytest.approx(2 / 3)
    assert row["observable_eff"] == row["observable_line"] == pytest.approx(1 / 3)
    assert "| 67 % / 33 % / 33 % |" in report.markdown()


def score_stub(kind: str, magnitude: float):
    from rig.diagnosis.report import Trial

    return Trial(kind, "actuator", magnitude, "apc-step", False, None, "none", 0, 0.2)
