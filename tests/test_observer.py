"""rig.observer core: alignment with the identifier's models, gaps, stale commands, E2E rejects."""

from __future__ import annotations

import can
import numpy as np
import pytest

from rig.codec import Codec
from rig.diagnosis.detector import Alarm
from rig.faults.spec import FaultClass
from rig.ident import CombinedModel, DelayStructure, NarxModel, Normalisation
from rig.observer import Answers, Estimate, Observer, observe_frames
from rig.observer.models import ScheduledModel
from rig.vocab import OBS_FAULT, OBSERVED, STEP_S


def narx(seed: int, na: int, nb: int, y_mean: float) -> NarxModel:
    """A small random NARX part with one input (the identifier's own model class)."""
    rng = np.random.default_rng(seed)
    structure = DelayStructure(na, nb, 1, 1)
    hidden = 3
    norm = Normalisation(np.array([50.0]), np.array([20.0]), y_mean, 2.0)
    return NarxModel(
        structure,
        norm,
        STEP_S,
        rng.normal(0, 0.3, (hidden, structure.d)),
        rng.normal(0, 0.1, hidden),
        rng.normal(0, 0.5, hidden),
        0.0,
    )


@pytest.fixture(scope="module")
def model() -> CombinedModel:
    return CombinedModel(narx(1, 3, 2, 7.0), narx(2, 2, 1, 3.0))


@pytest.fixture
def codec() -> Codec:
    return Codec()


def signals(n: int, seed: int = 0):
    """Inputs and output on the DBC's resolution (0.01 %, 0.001 bar), as decoded from the bus."""
    rng = np.random.default_rng(seed)
    pcsv = np.clip(20 + 5 * np.sin(np.arange(n) / 7) + rng.normal(0, 1, n), 10, 30)
    sol = np.clip(60 + 30 * np.sin(np.arange(n) / 11), 0, 100)
    y = 3 + 2 * np.sin(np.arange(n) / 9) + rng.normal(0, 0.05, n)
    return np.round(np.column_stack([pcsv, sol]), 2), np.round(y, 3)


def status(codec: Codec, lockstep: bool, t: float):
    msg = codec.encode("TCU_Status", {"Clock_Mode": int(lockstep)})
    msg.timestamp = t
    return msg


def traffic(codec: Codec, u, y, ticks=None, t0: float = 100.0, skip_commands=(), failsafe=()):
    """A realtime TCU: its power-up status, then command and pressure per step, timestamped as
    on the bus."""
    ticks = range(len(y)) if ticks is None else ticks
    out = [status(codec, False, t0 - 0.005)]
    for k, tick in enumerate(ticks):
        t = t0 + k * STEP_S
        if k not in skip_commands:
            cmd = codec.encode(
                "HIL_DutyCmd", {"PCSV_Duty": u[k, 0], "SOL_Duty": u[k, 1], "Cmd_Tick": tick % 65536}
            )
            cmd.timestamp = t
            out.append(cmd)
        p = codec.encode(
            "TCU_Pressure",
            {
                "P_Eff": y[k],
                "P_Line": 6.0,
                "Step_Tick": tick % 65536,
                "Cmd_Timeout": int(k in failsafe),
                "Failsafe_Active": int(k in failsafe),
            },
        )
        p.timestamp = t + 0.0004
        out.append(p)
    return out


def run(model, codec, frames):
    observer = Observer(model, codec)
    return observer, [e for e in map(observer.feed, frames) if e is not None]


def test_estimates_match_the_identifiers_batch_prediction_and_simulation(model, codec):
    u, y = signals(200)
    observer, est = run(model, codec, traffic(codec, u, y))
    assert len(est) == 200 and observer.stats.processed == 401
    y_q = np.array([e.p_eff for e in est])
    n0 = model.n0
    one_step = model.predict(u, y_q)
    free_run = model.simulate(u, y_q)
    pred_valid = np.array([e.pred_valid for e in est])
    assert not pred_valid[: n0 - 1].any() and pred_valid[n0 - 1 :].all()
    for k in range(n0, 200):
        assert est[k].sim_valid
        assert est[k - 1].p_eff_pred == pytest.approx(one_step[k], abs=1e-9)
        assert est[k].p_eff_sim == pytest.approx(free_run[k], abs=1e-9)
        assert est[k].residual == pytest.approx(y_q[k] - one_step[k], abs=1e-9)
    assert not any(e.sim_valid for e in est[:n0])


def test_step_tick_gap_reinitialises_and_refills(model, codec):
    u, y = signals(120)
    ticks = list(range(60)) + list(range(65, 125))  # five steps missing
    observer, est = run(model, codec, traffic(codec, u, y, ticks))
    assert observer.stats.gaps == 1
    n0 = model.n0
    after = est[60:]
    assert not any(e.pred_valid for e in after[: n0 - 1]) and not any(
        e.sim_valid for e in after[:n0]
    )
    assert all(e.sim_valid for e in after[n0:])
    # After the gap the observer is exactly a fresh one started on the second segment.
    _, fresh = run(model, Codec(), traffic(Codec(), u[60:], y[60:], ticks[60:]))
    assert [e.p_eff_sim for e in after] == pytest.approx([e.p_eff_sim for e in fresh], abs=1e-9)


def test_step_tick_wrap_is_not_a_gap(model, codec):
    u, y = signals(40)
    observer, est = run(model, codec, traffic(codec, u, y, [65520 + k for k in range(40)]))
    assert observer.stats.gaps == 0
    assert est[-1].sim_valid and est[-1].step_tick == (65520 + 39) % 65536


def test_stale_commands_invalidate_until_refilled(model, codec):
    u, y = signals(150)
    silent = set(range(50, 57))  # 70 ms without HIL_DutyCmd
    observer, est = run(model, codec, traffic(codec, u, y, skip_commands=silent))
    assert observer.stats.stale == 1 and observer.stats.gaps == 0
    stale = [k for k, e in enumerate(est) if not e.pred_valid and k > 40]
    # Pressures 50..53 come within 50 ms of the last command (step 49); 54..56 do not.
    assert stale[:3] == [54, 55, 56]
    n0 = model.n0
    assert all(not est[k].sim_valid for k in range(54, 57 + n0))
    assert all(est[k].sim_valid for k in range(57 + n0, 150))


def test_failsafe_flag_is_treated_as_stale(model, codec):
    u, y = signals(80)
    observer, est = run(model, codec, traffic(codec, u, y, failsafe={30}))
    assert observer.stats.stale == 1
    assert not est[30].pred_valid and not est[30].sim_valid
    assert est[31 + model.n0].sim_valid


def test_bad_crc_and_repeated_counter_are_counted_and_ignored(model, codec):
    u, y = signals(60)
    frames = traffic(codec, u, y)
    reference = [e for e in map(Observer(model, Codec()).feed, list(frames)) if e is not None]
    command, pressure = frames[41], frames[42]  # step 20
    assert command.arbitration_id == codec.frame_id("HIL_DutyCmd")
    bad = can.Message(
        arbitration_id=command.arbitration_id,
        data=bytearray(command.data),
        is_extended_id=False,
        timestamp=command.timestamp,
    )
    bad.data[3] ^= 0xFF  # corrupt a command's SOL duty: CRC fails
    repeated = can.Message(
        arbitration_id=pressure.arbitration_id,
        data=bytes(pressure.data),
        is_extended_id=False,
        timestamp=pressure.timestamp + 0.0001,
    )
    noisy = [*frames[:41], bad, *frames[41:43], repeated, *frames[43:]]
    foreign = codec.encode("TCU_CmdStats", {"Cmd_Accepted": 1})
    foreign.timestamp = frames[10].timestamp
    noisy.insert(10, foreign)  # not an input: ignored, not counted
    observer, est = run(model, codec, noisy)
    assert observer.stats.rejected == {"crc": 1, "counter": 1}
    assert observer.stats.processed == 121
    assert [e.p_eff_sim for e in est] == pytest.approx([e.p_eff_sim for e in reference], abs=1e-12)


def test_swap_model_keeps_validity_and_matches_the_new_model(model, codec):
    other = CombinedModel(narx(3, 3, 2, 7.0), narx(4, 3, 2, 3.0))
    u, y = signals(100)
    frames = traffic(codec, u, y)
    observer = Observer(model, codec)
    est = [e for e in map(observer.feed, frames[:100]) if e is not None]  # 50 steps
    observer.swap_model(other)
    est += [e for e in map(observer.feed, frames[100:]) if e is not None]
    assert all(e.pred_valid and e.sim_valid for e in est[model.n0 + 1 :])
    y_q = np.array([e.p_eff for e in est])
    one_step = other.predict(u, y_q)
    for k in range(51, 100):
        assert est[k - 1].p_eff_pred == pytest.approx(one_step[k], abs=1e-9)


def test_a_swap_that_fails_while_warming_up_leaves_the_old_model_running(model, codec):
    """The new model's predictor breaks on the 20th step of its warm-up: the observer keeps the
    old model with all its state, as if the swap had never been tried."""

    class Breaking:
        prefilter = None

        def predictor(self):
            inner, pushed = other.predictor(), []

            class Predictor:
                ready = property(lambda _: inner.ready)
                predict_next = inner.predict_next
                simulate_next = inner.simulate_next
                reset = inner.reset

                def push(self, u_k, y_k):
                    pushed.append(1)
                    if len(pushed) == 20:
                        raise ZeroDivisionError("float division by zero")
                    inner.push(u_k, y_k)

            return Predictor()

    other = CombinedModel(narx(3, 3, 2, 7.0), narx(4, 3, 2, 3.0))
    u, y = signals(100)
    frames = traffic(codec, u, y)
    _, untouched = run(model, codec, frames)
    observer = Observer(model, codec)
    est = [e for e in map(observer.feed, frames[:100]) if e is not None]
    with pytest.raises(ZeroDivisionError):
        observer.swap_model(Breaking())
    assert observer.model is model
    est += [e for e in map(observer.feed, frames[100:]) if e is not None]
    assert est == untouched


def test_offline_run_metrics_have_the_identifiers_shape(model, codec):
    u, y = signals(300)
    result = observe_frames(traffic(codec, u, y), model, codec)
    metrics = result.metrics()
    assert set(metrics) == {"one_step", "free_run"}
    for values in metrics.values():
        assert set(values) == {"rmse", "max_abs", "p99_abs", "fit_percent"}
        assert values["rmse"] > 0 and values["max_abs"] >= values["p99_abs"]
    assert result.frames == 601 and result.frames_per_second > 0


def test_lockstep_pairs_each_step_with_the_command_of_its_tick(model, codec):
    """Commands run eight steps ahead of their answers, as `rig excite` sends them in lockstep."""
    u, y = signals(120)
    window = 8
    out = [status(codec, True, 99.0)]
    t = 100.0
    for k in range(120 + window):
        if k < 120:
            cmd = codec.encode(
                "HIL_DutyCmd", {"PCSV_Duty": u[k, 0], "SOL_Duty": u[k, 1], "Cmd_Tick": k}
            )
            cmd.timestamp = t
            out.append(cmd)
        if k >= window:
            j = k - window
            p = codec.encode("TCU_Pressure", {"P_Eff": y[j], "Step_Tick": j})
            p.timestamp = t + 0.0001
            out.append(p)
        t += 0.0005  # much faster than real time: no command timeout applies in lockstep
    _, est = run(model, codec, out)
    assert len(est) == 120
    one_step = model.predict(u, y)
    assert all(e.sim_valid for e in est[model.n0 :])
    for k in range(model.n0, 120):
        assert est[k - 1].p_eff_pred == pytest.approx(one_step[k], abs=1e-9)


def test_lockstep_step_without_its_command_invalidates(model, codec):
    u, y = signals(60)
    frames = traffic(codec, u, y, skip_commands={30})
    frames[0] = status(codec, True, 99.0)
    observer, est = run(model, codec, frames)
    assert observer.stats.stale == 1
    assert not est[30].pred_valid and est[30 + model.n0 + 1].sim_valid


def test_no_estimate_is_valid_before_the_tcu_clock_mode_is_known(model, codec):
    u, y = signals(40)
    observer, est = run(model, codec, traffic(codec, u, y)[1:])
    assert not any(e.pred_valid or e.sim_valid for e in est)
    assert observer.lockstep is None


class Prefiltered:
    """A model with a header ``prefilter``, as the identifier writes for low-passed data."""

    def __init__(self, model, prefilter: dict) -> None:
        self.model, self.prefilter = model, prefilter

    def predictor(self):
        return self.model.predictor()


def test_a_prefiltered_model_gets_its_low_pass_run_causally_on_live_data(model, codec):
    from scipy import signal

    from rig.ident.filtering import butter_sos, prefilter_header

    u, y = signals(200)
    _, est = run(Prefiltered(model, prefilter_header(STEP_S, 10.0)), codec, traffic(codec, u, y))
    sos = butter_sos(STEP_S)
    raw = np.column_stack([u, [e.p_eff for e in est]])
    filtered = signal.sosfilt(
        sos, raw, axis=0, zi=signal.sosfilt_zi(sos)[:, :, None] * raw[0][None, None, :]
    )[0]
    u_f, y_f = filtered[:, :2], filtered[:, 2]
    one_step, free_run = model.predict(u_f, y_f), model.simulate(u_f, y_f)
    assert [e.p_eff_model for e in est] == pytest.approx(list(y_f), abs=1e-9)
    assert not np.allclose(y_f, raw[:, 2], atol=1e-3)  # the filter did act
    for k in range(model.n0, 200):
        assert est[k - 1].p_eff_pred == pytest.approx(one_step[k], abs=1e-9)
        assert est[k].p_eff_sim == pytest.approx(free_run[k], abs=1e-9)
        assert est[k].residual == pytest.approx(y_f[k] - one_step[k], abs=1e-9)


def test_a_model_file_with_a_bad_prefilter_is_refused_at_load(tmp_path):
    from rig.errors import ModelFileError
    from rig.ident import save_model
    from rig.observer import load_observer_model

    bad = CombinedModel(narx(1, 3, 2, 7.0), narx(2, 2, 1, 3.0))
    bad.mpc.meta["prefilter"] = {"kind": "butterworth", "sos": [[1.0, 2.0, 3.0]]}
    save_model(bad, tmp_path / "combined.npz")
    with pytest.raises(
        ModelFileError, match=r"combined\.npz: prefilter: 'sos' must be rows of six"
    ):
        load_observer_model(tmp_path)


def oil_status(codec: Codec, oil_temp_c: float, t: float):
    msg = codec.encode("TCU_Status", {"Clock_Mode": 0, "Oil_Temp": oil_temp_c})
    msg.timestamp = t
    return msg


def scheduled(temps=(-20.0, 40.0, 90.0)):
    bands = []
    for i, t in enumerate(temps):
        mpc, apc = narx(10 + i, 3, 2, 7.0), narx(20 + i, 2, 1, 3.0)
        for part in (mpc, apc):
            part.meta["oil_temps_c"] = [t]
        bands.append((t, CombinedModel(mpc, apc)))
    return ScheduledModel(tuple(bands))


def test_the_observer_runs_the_band_nearest_the_bus_oil_temperature(codec):
    schedule = scheduled()
    u, y = signals(120)
    frames = traffic(codec, u, y)
    # the oil warms from -20 to 85 C half way through (TCU_Status every 10 steps)
    temps = [-20.0] * 6 + [85.0] * 6
    with_status = []
    for k, frame in enumerate(frames):
        with_status.append(frame)
        if k > 0 and k % 20 == 0:
            with_status.append(oil_status(codec, temps[k // 20 - 1], frame.timestamp + 1e-4))
    observer = Observer(schedule, codec)
    est = [e for e in map(observer.feed, with_status) if e is not None]
    hot = schedule.for_oil_temp(90.0)
    assert observer.oil_temp_c == 85.0 and observer.active_model is hot
    assert not observer.oil_temp_warned  # 85 C is within the trained -20..90 C
    # after the switch the estimates are the hot band's, warmed up on the steps since the start
    y_q = np.array([e.p_eff for e in est])
    one_step = hot.predict(u, y_q)
    for k in range(80, 119):
        assert est[k - 1].p_eff_pred == pytest.approx(one_step[k], abs=1e-9)
    cold = schedule.for_oil_temp(-20.0)
    assert cold is not hot and cold.predict(u, y_q)[100] != pytest.approx(one_step[100])


def test_the_observer_warns_once_outside_the_trained_oil_temperatures(model, codec, caplog):
    trained = CombinedModel(narx(1, 3, 2, 7.0), narx(2, 2, 1, 3.0))
    for part in (trained.mpc, trained.apc):
        part.meta["oil_temps_c"] = [40.0]
    observer = Observer(trained, codec)
    with caplog.at_level("WARNING", logger="rig.observer.core"):
        observer.feed(oil_status(codec, 45.0, 1.0))  # within the margin
        assert not observer.oil_temp_warned and not caplog.records
        for t in (2.0, 3.0, 4.0):
            observer.feed(oil_status(codec, 90.0, t))
    warnings = [r for r in caplog.records if "trained at 40 C" in r.getMessage()]
    assert observer.oil_temp_warned and len(warnings) == 1
    assert observer.active_model is trained


def test_a_models_directory_of_temperature_bands_loads_as_a_schedule(tmp_path):
    from rig.ident import save_model
    from rig.observer.models import band_dir_name, load_observer_model, trained_oil_temps

    schedule = scheduled((90.0, -20.0))
    for t, band in schedule.bands:
        save_model(band, tmp_path / band_dir_name(t) / "combined.npz")
    loaded = load_observer_model(tmp_path)
    assert isinstance(loaded, ScheduledModel)
    assert [t for t, _ in loaded.bands] == [-20.0, 90.0]
    assert trained_oil_temps(loaded) == [-20.0, 90.0]


def test_answers_are_the_frames_of_the_estimate_signals():
    """The daemon's frames (OBS_Fault from its templates) are those Codec.encode makes of the
    estimate's signals, counters included, through alarms (one past 655.35 s) and back."""
    answers, codec = Answers(Codec()), Codec()
    rng = np.random.default_rng(5)
    for k in range(300):
        tick = (65530 + k) % 65536  # across the wrap
        alarm = None
        if 100 <= k < 180 or 250 <= k < 260:
            cls = (FaultClass.SENSOR, FaultClass.ACTUATOR, FaultClass.BUS)[k % 3]
            confidence = 1.0 if k == 101 else float(rng.uniform(0.5, 1.0))
            onset = 100 if k < 180 else -70000  # Time_Since_Onset saturates at 655.35 s
            alarm = Alarm(k, cls, confidence, onset, 1.0, 2.0, k in (100, 250))
        estimate = Estimate(
            tick, k * STEP_S, 3.0, 3.0, True, 3.1, True, float(rng.normal(3, 1)), 0.01, alarm
        )
        pressure = codec.encode(OBSERVED, estimate.signals())
        fault = codec.encode(OBS_FAULT, estimate.fault_signals())
        assert bytes(answers.pressure(estimate).data) == bytes(pressure.data)
        msg = answers.fault(estimate)
        assert bytes(msg.data) == bytes(fault.data), k
        assert msg.arbitration_id == fault.arbitration_id and not msg.is_extended_id
