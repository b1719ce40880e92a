"""``rig control``: references, the registry, metrics, feedback loss (in process), and each
controller as a separate process against a real ``rig tcu`` over the loopback hub.

The controllers run on the shipped models: these tests check the controllers' behaviour,
not the identifier's accuracy, so the tracking bounds are generous.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import can
import numpy as np
import pytest
from benchmark_scripts import load_benchmark

import rig
from rig.bus.hub_process import HubProcess
from rig.campaign import Supervisor
from rig.codec import Codec
from rig.control.controllers import (
    CONTROLLERS,
    OFFSET_MAX,
    OFFSET_MIN_GAIN,
    Controller,
    Observation,
    make_controller,
    register,
)
from rig.control.loop import SAFE_SOL, ControlLoop, ControlRun
from rig.control.metrics import run_metrics
from rig.control.model import ControlModel, VirtualSensor
from rig.control.reference import (
    OPEN_BAR,
    TUNING_SEED,
    build_reference,
    read_reference,
    tuning_reference,
)
from rig.errors import ConfigError, ProfileError
from rig.excite.inprocess import lockstep_tcu
from rig.plant import Plant, load_params
from rig.vocab import PRESSURE


@pytest.fixture(scope="module")
def model():
    return ControlModel.load(rig.MODELS_DIR)


class RecordingPlant:
    """The real plant, recording the duties of every step it ran."""

    def __init__(self) -> None:
        self.plant = Plant(load_params(), seed=5)
        self.applied: list[tuple[float, float]] = []

    def step(self, pcsv: float, sol: float) -> tuple[float, float]:
        self.applied.append((pcsv, sol))
        return self.plant.step(pcsv, sol)

    def reset(self, *args) -> None:
        self.plant.reset(*args)


class CorruptingBus(can.BusABC):
    """The controller's bus: TCU_Pressure frames from tick ``bad_from`` on fail their CRC."""

    def __init__(self, inner: can.BusABC, bad_from: int) -> None:
        self.inner, self.bad_from = inner, bad_from
        self.codec = Codec()
        self.pressure_id = self.codec.frame_id(PRESSURE)
        super().__init__(channel=inner.channel_info)

    def send(self, msg, timeout=None):
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout):
        msg = self.inner.recv(timeout)
        if msg is not None and msg.arbitration_id == self.pressure_id:
            tick = self.codec.decode(msg).signals["Step_Tick"]
            if tick >= self.bad_from:
                data = bytearray(msg.data)
                data[0] ^= 0xFF
                msg.data = data
        return msg, False

    def shutdown(self):
        self.inner.shutdown()
        super().shutdown()


@pytest.fixture
def tcu():
    """A lockstep TCU with the real plant in a thread on a private virtual channel."""
    with lockstep_tcu(RecordingPlant(), "control") as answering:
        yield answering


# -- references ------------------------------------------------------------------------


def test_shift_presets_have_their_phases():
    up = build_reference("upshift")
    names = [name for name, _, _ in up.phases]
    assert names == ["open", "fill-pulse", "fill-hold", "torque-ramp", "hold", "release", "open"]
    assert up.p_ref[0] == OPEN_BAR and up.p_ref.max() == 4.5
    down = build_reference("downshift")
    assert "release" in [name for name, _, _ in down.phases]
    shifts = build_reference("shifts", duration=12.0)
    assert len(shifts) == 1200 and [n for n, _, _ in shifts.phases].count("fill-pulse") >= 2


def test_tuning_reference_is_seeded_shifts_apart_from_the_presets():
    """The tuning set: the presets' phases, drawn levels; never one of the evaluation presets."""
    tuning = tuning_reference(duration=20.0)
    assert len(tuning) == 2000 and tuning.meta == {"type": "tuning", "seed": TUNING_SEED}
    np.testing.assert_array_equal(tuning.p_ref, tuning_reference(duration=20.0).p_ref)
    assert not np.array_equal(tuning.p_ref, tuning_reference(TUNING_SEED + 1, 20.0).p_ref)
    names = {name for name, _, _ in tuning.phases}
    assert {"fill-pulse", "fill-hold", "torque-ramp", "hold", "slip", "release"} <= names
    shifts = build_reference("shifts", duration=20.0).p_ref
    assert np.abs(tuning.p_ref - shifts).max() > 1.0
    holds = {round(float(tuning.p_ref[s]), 3) for n, s, _ in tuning.phases if n == "hold"}
    assert len(holds) >= 4 and not holds & {3.5, 4.0, 4.5}  # the presets' targets


def test_tuning_script_sweeps_on_the_tuning_set(capsys):
    tuning = load_benchmark("control_tuning")
    tuning.main(["--seconds", "3", "--move-weights", "0.001", "--offset-gains", "0.02", "0.05"])
    out = capsys.readouterr().out
    assert f"tuning reference (seed {TUNING_SEED}, 3 s, 300 steps)" in out
    rows = [line for line in out.splitlines() if line.startswith("| 0.001 |")]
    assert len(rows) == 2 and all(len(row.split("|")) == 8 for row in rows)


def test_reference_csv_reads_and_resamples(tmp_path):
    path = tmp_path / "ref.csv"
    path.write_text("# a ramp\nt,p_ref\n0,0\n1,2\n")
    ref = read_reference(path)
    assert len(ref) == 101 and ref.p_ref[50] == pytest.approx(1.0)


@pytest.mark.parametrize(
    "text, message",
    [
        ("t,p_ref\n0,1\n0.5,x\n", r"bad\.csv:3: p_ref 'x' is not a finite number"),
        ("t,p_ref\n0,1\n0.5,12\n", r"bad\.csv:3: p_ref 12 is outside -2\.\.7 bar"),
        ("t,p_ref\n0,1\n0,2\n", r"bad\.csv:3: t 0 does not increase"),
        ("t,pressure\n0,1\n", r"bad\.csv:1: header lacks column\(s\) p_ref"),
    ],
)
def test_bad_reference_file_names_file_line_and_column(tmp_path, text, message):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ProfileError, match=message):
        read_reference(path)


def test_bad_reference_file_is_a_one_line_error_of_the_command(tmp_path, isolated):
    path = tmp_path / "bad.csv"
    path.write_text("t,p_ref\n0,1\n0.5,x\n")
    done = subprocess.run(
        [sys.executable, "-m", "rig", "control", "csv", "--file", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode != 0
    assert done.stderr.strip().splitlines() == [
        f"rig control: error: {path}:3: p_ref 'x' is not a finite number"
    ]


# -- registry and model ------------------------------------------------------------------


def test_registry_has_pi_and_mpc_and_takes_new_controllers(model):
    assert {"pi", "mpc"} <= set(CONTROLLERS)
    with pytest.raises(ConfigError, match=r"unknown controller 'lqr'; registered: .*mpc, pi"):
        make_controller("lqr", model)

    class Hold(Controller):
        name = "hold-test"
        description = "holds the SOL duty"

        def start(self, pcsv, sol, pressure):
            self.sol = sol

        def update(self, obs: Observation) -> float:
            return self.sol

    try:
        register(Hold)
        assert isinstance(make_controller("hold-test", model), Hold)
        with pytest.raises(ValueError, match="registered twice"):
            register(Hold)
    finally:
        CONTROLLERS.pop("hold-test", None)


def test_rollout_jacobian_matches_finite_differences(model):
    state = model.state()
    state.reset_to(30.0, 55.0, model.steady_pressure(30.0, 55.0))
    sol = np.linspace(55.0, 66.0, 20)
    pcsv = np.full(20, 30.0)
    y, jac = model.rollout(state, pcsv, sol, jacobian=True)
    for m in (0, 7, 19):
        bumped = sol.copy()
        bumped[m] += 1e-4
        y2, _ = model.rollout(state, pcsv, bumped)
        np.testing.assert_allclose((y2 - y) / 1e-4, jac[:, m], atol=1e-3)
    assert np.all(jac[:1] == 0.0)  # y[k+1] does not depend on the commands still to come


def test_mpc_compiles_its_step_before_the_first_step():
    """In realtime a first-step compile (seconds on a clean checkout) would lose the feedback."""
    code = (
        "import numpy as np, rig\n"
        "from numba.core.registry import CPUDispatcher\n"
        "from rig.control import kernel\n"
        "from rig.control.controllers import Observation, make_controller\n"
        "from rig.control.model import ControlModel\n"
        "def compiled():\n"
        "    return {name: len(f.signatures) for name, f in vars(kernel).items()\n"
        "            if isinstance(f, CPUDispatcher)}\n"
        "mpc = make_controller('mpc', ControlModel.load(rig.MODELS_DIR))\n"
        "built = compiled()\n"
        "mpc.start(30.0, 20.0, -1.5)\n"
        "mpc.update(Observation(30.0, 20.0, -1.4, False, np.full(21, 3.0), np.full(20, 30.0)))\n"
        "print(built['mpc_step'], built == compiled())\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["1", "True"]


class NumpyMpc:
    """The MPC's step written out in numpy, on its own state: the compiled step's specification."""

    def __init__(self, mpc) -> None:
        self.mpc, self.model = mpc, mpc.model
        self.lowpass, self.state = mpc.lowpass, mpc.model.state()
        self.ff_starts = 0

    def start(self, pcsv: float, sol: float, pressure: float) -> None:
        self.y_model = self.model.steady_pressure(pcsv, sol)
        self.state.reset_to(pcsv, sol, self.y_model)
        self.xp, self.xs, self.xy = (self.lowpass.settled(v) for v in (pcsv, sol, pressure))
        self.past_ref = None
        self.offset = 0.0
        self.theta = np.full(self.mpc.blocks, sol)

    def update(self, obs: Observation) -> float:
        mpc, model = self.mpc, self.model
        self.xp, pf_k = self.lowpass.step(self.xp, obs.pcsv)
        self.xs, sf_k = self.lowpass.step(self.xs, obs.sol)
        yf_k = obs.pressure
        if not obs.filtered:
            self.xy, yf_k = self.lowpass.step(self.xy, obs.pressure)
        if self.past_ref is None:
            self.past_ref = np.full(mpc.ref_delay, float(obs.reference[0]))
        s = sf_k + self.offset
        gain = (model.steady_pressure(pf_k, s + 1.0) - model.steady_pressure(pf_k, s - 1.0)) / 2
        if gain > OFFSET_MIN_GAIN:
            self.offset += mpc.offset_gain * (yf_k - self.y_model) / gain
            self.offset = min(max(self.offset, -OFFSET_MAX), OFFSET_MAX)
        self.state.push(pf_k, sf_k + self.offset, self.y_model)
        self.y_model = model.next_output(self.state)
        self.theta = self.solve(obs, obs.sol)
        if mpc.ref_delay:
            self.past_ref = np.append(self.past_ref[1:], obs.reference[0])
        return float(self.theta[0])

    def solve(self, obs: Observation, sol_now: float) -> np.ndarray:
        mpc, model, n = self.mpc, self.model, self.mpc.horizon
        size = n // mpc.blocks
        lo, hi = mpc.sol_limits
        expand = np.kron(np.eye(mpc.blocks), np.ones((size, 1)))
        moves = np.eye(n) - np.eye(n, k=-1)
        pf = self.lowpass.predict(self.xp, obs.pcsv_plan[:n])
        rf = np.concatenate([self.past_ref, obs.reference])[: n + 1]
        toeplitz = self.lowpass.toeplitz[:n, :n]
        free_s = self.lowpass.free[:n] @ self.xs + self.offset

        def cost(theta):
            u = expand @ theta
            y, _ = model.rollout(self.state, pf, free_s + toeplitz @ u)
            du = moves @ u
            du[0] -= sol_now
            return np.sum((y - rf) ** 2) + mpc.move_weight * np.sum(du**2)

        plan, ref = obs.pcsv_plan, obs.reference
        ff = np.clip(
            [
                model.feedforward(
                    plan[min((i + 1) * size, len(plan)) - 1],
                    ref[min((i + 1) * size, len(ref) - 1)],
                )
                for i in range(mpc.blocks)
            ],
            lo,
            hi,
        )
        if cost(ff) < cost(self.theta):
            theta = ff
            self.ff_starts += 1
        else:
            theta = self.theta.copy()
        for _ in range(mpc.iterations):
            u = expand @ theta
            y, jac = model.rollout(self.state, pf, free_s + toeplitz @ u, jacobian=True)
            j_theta = jac @ toeplitz @ expand
            du = moves @ u
            du[0] -= sol_now
            d_theta = moves @ expand
            hess = j_theta.T @ j_theta + mpc.move_weight * d_theta.T @ d_theta
            grad = j_theta.T @ (y - rf) + mpc.move_weight * d_theta.T @ du
            hess += (1e-6 + 1e-3 * np.trace(hess) / mpc.blocks) * np.eye(mpc.blocks)
            theta = np.clip(theta + np.linalg.solve(hess, -grad), lo, hi)
        previous = sol_now
        for i in range(mpc.blocks):
            theta[i] = np.clip(np.clip(theta[i], previous - mpc.rate, previous + mpc.rate), lo, hi)
            previous = theta[i]
        return theta


@pytest.mark.parametrize("feedback, iterations", [("sensor", 1), ("sensor", 3), ("observer", 1)])
def test_compiled_mpc_step_equals_its_numpy_specification(model, feedback, iterations):
    """Along a closed-loop upshift on a unit of its own, the compiled step gives numpy's duties."""
    mpc = make_controller("mpc", model, iterations=iterations)
    spec = NumpyMpc(mpc)
    plant = Plant(load_params(overrides={"apc.sol_coil_resistance_ohm": 3.4}), seed=3)
    sensor = VirtualSensor(model) if feedback == "observer" else None
    reference = build_reference("upshift")
    pcsv = model.line_pressure_duty(4.5)
    sol = 20.0
    plant.reset(pcsv, sol)
    for controller in (mpc, spec):
        controller.start(pcsv, sol, OPEN_BAR)
    if sensor is not None:
        sensor.start(pcsv, sol)
    for k in range(len(reference) - 1):
        _, p_eff = plant.step(pcsv, sol)
        pressure = p_eff if sensor is None else sensor.update(pcsv, sol)
        obs = Observation(
            pcsv, sol, pressure, sensor is not None, reference.preview(k + 1, 21), np.full(20, pcsv)
        )
        sol = mpc.update(obs)
        np.testing.assert_allclose(sol, spec.update(obs), atol=1e-9)
        np.testing.assert_allclose(mpc.theta, spec.theta, atol=1e-9)
        np.testing.assert_allclose(mpc.offset, spec.offset, atol=1e-12)
    assert mpc.ff_starts == spec.ff_starts > 0
    assert (abs(mpc.offset) > 0.1) == (feedback == "sensor"), mpc.offset


def test_line_pressure_rule_keeps_the_margin(model):
    assert model.line_pressure_duty(-1.5) == 30.0  # low requests: the lowest line pressure
    high = model.line_pressure_duty(5.5)
    assert 11.0 <= high < 25.0  # a high request raises the line pressure (lower PCSV duty)


def test_pi_gains_come_from_the_models_step_response(model):
    pi = make_controller("pi", model)
    fit = pi.fit
    assert fit.gain > 0 and fit.tau_s > 0
    assert pi.kc == pytest.approx(fit.tau_s / (fit.gain * 2 * max(fit.dead_s, 0.01)), rel=0.01)


# -- the loop in process -----------------------------------------------------------------


@pytest.mark.parametrize(
    "name, feedback", [("pi", "sensor"), ("ilc", "sensor"), ("mpc", "sensor"), ("mpc", "observer")]
)
def test_each_controller_tracks_an_upshift(tcu, model, name, feedback):
    channel, _ = tcu
    with can.Bus(interface="virtual", channel=channel) as bus:
        run = ControlLoop(bus, model).run(
            build_reference("upshift"),
            make_controller(name, model),
            feedback=feedback,
            progress=False,
        )
    metrics = run_metrics(run)
    assert run.aborted is None and metrics["failsafe_steps"] == 0 and metrics["lost_steps"] == 0
    assert metrics["rmse_bar"] < 1.5  # an open loop (SOL held) errs by over 2.5 bar
    hold = next((s, e) for n, s, e in run.reference.phases if n == "hold")
    assert np.abs(run.p_meas[hold[0] + 50 : hold[1]] - 4.5).mean() < 0.5


def test_mpc_leaves_the_open_clutch_on_repeated_shifts(tcu, model):
    """Open, the model's Jacobian is zero: the MPC must still fill the clutch on every shift."""
    channel, _ = tcu
    reference = build_reference("shifts")
    with can.Bus(interface="virtual", channel=channel) as bus:
        run = ControlLoop(bus, model).run(reference, make_controller("mpc", model), progress=False)
    assert run_metrics(run)["rmse_bar"] < 1.5  # stuck open after a release: 1.9-2.7 bar
    for name, start, end in reference.phases:
        if name == "hold" and end - start > 40:
            assert np.nanmean(run.p_meas[start + 30 : end]) > reference.p_ref[start] - 1.0, (
                f"the clutch stayed open in the hold at step {start}"
            )


def test_ilc_learns_over_repeated_shifts(tcu, model):
    """Every repeated shift's error falls iteration to iteration; the run beats plain PI."""
    channel, _ = tcu
    reference = build_reference("shifts", duration=20.0, level=4.0)  # every up/down alike
    with can.Bus(interface="virtual", channel=channel) as bus:
        loop = ControlLoop(bus, model)
        pi = loop.run(reference, make_controller("pi", model), progress=False)
        ilc = make_controller("ilc", model)
        learnt = loop.run(reference, ilc, progress=False)
    shifts: dict[int, list[float]] = {}
    for number, iteration, rmse in ilc.history:
        assert iteration == len(shifts.setdefault(number, []))
        shifts[number].append(rmse)
    repeated = [errors for errors in shifts.values() if len(errors) >= 3]
    assert len(repeated) == 2  # the up- and the down-shift
    for errors in repeated:
        assert errors[-1] < 0.8 * errors[0], errors
    assert run_metrics(learnt)["rmse_bar"] < 0.95 * run_metrics(pi)["rmse_bar"]
    assert learnt.failsafe_steps == 0


def test_bad_crc_feedback_drives_the_safe_duty_within_50_ms(tcu, model):
    channel, runner = tcu
    events: list[str] = []
    bad_from = 80
    with CorruptingBus(can.Bus(interface="virtual", channel=channel), bad_from) as bus:
        run = ControlLoop(bus, model).run(
            build_reference("upshift"),
            make_controller("mpc", model),
            timeout_s=0.05,
            progress=False,
            on_event=events.append,
        )
    # the last valid feedback is step 79; the safe duty goes out within 5 steps (50 ms)
    first = int(np.flatnonzero(run.failsafe)[0])
    assert bad_from < first <= bad_from - 1 + 5
    assert np.all(run.sol[first : len(run.failsafe)][run.failsafe[first:]] == SAFE_SOL)
    assert run.bad_frames >= first - bad_from
    assert run.failsafe_events == 1 and any("safe duty" in text for text in events)
    assert run.aborted is not None and "no TCU_Pressure answer" in run.aborted
    applied = np.array(runner.core.plant.applied)
    assert (applied[first:, 1] == SAFE_SOL).all()  # the TCU ran on the safe duty
    assert run_metrics(run)["failsafe_steps"] == run.failsafe_steps > 0


def test_stopped_tcu_drives_the_safe_duty(tcu, model):
    channel, runner = tcu
    stop_at = 60

    class StopTcu(Controller):
        """Wraps the MPC and stops the TCU after ``stop_at`` steps."""

        name = "stop-tcu"
        description = ""

        def __init__(self, model):
            super().__init__(model)
            self.inner, self.steps = make_controller("mpc", model), 0

        def start(self, *args):
            self.inner.start(*args)

        def update(self, obs):
            self.steps += 1
            if self.steps == stop_at:
                runner.stop()
            return self.inner.update(obs)

    with can.Bus(interface="virtual", channel=channel) as bus:
        run = ControlLoop(bus, model).run(
            build_reference("upshift"),
            StopTcu(model),
            timeout_s=0.05,
            progress=False,
            on_event=lambda text: None,
        )
    answered = int(np.flatnonzero(np.isfinite(run.p_meas))[-1])
    first = int(np.flatnonzero(run.failsafe)[0])
    assert 0 < first - answered <= 5 and run.sol[first] == SAFE_SOL
    assert run.lost_steps >= 5


def test_metrics_of_a_known_run():
    ref = build_reference("upshift")
    n = len(ref)
    p_meas = ref.p_ref + 0.1
    fill = next((s, e) for name, s, e in ref.phases if name == "fill-hold")
    p_meas[fill[0] + 3] = ref.p_ref[fill[0] + 3] + 0.4
    result = ControlRun(
        ref,
        "x",
        "sensor",
        "lockstep",
        ref.p_ref.copy(),
        p_meas,
        p_meas.copy(),
        np.full(n, 30.0),
        np.linspace(20, 60, n),
        np.zeros(n, dtype=bool),
        np.full(n, 1e-3),
        np.full(n, 5e-4),
    )
    metrics = run_metrics(result)
    assert metrics["max_error_bar"] == pytest.approx(0.4)
    assert metrics["fill_overshoot_bar"] == pytest.approx(0.4)
    assert metrics["rmse_bar"] == pytest.approx(np.sqrt((0.01 * (n - 1) + 0.16) / n), rel=1e-3)
    assert metrics["sol_tv_pct"] == pytest.approx(40.0)
    assert metrics["compute_ms_p99"] == pytest.approx(1.0)
    assert metrics["compute_cpu_ms_p99"] == pytest.approx(0.5)


# -- as processes over the loopback hub ----------------------------------------------------


@pytest.mark.slow
def test_controllers_as_processes_against_rig_tcu(isolated):
    """``rig control`` runs with each controller against a real ``rig tcu`` child process."""
    with HubProcess() as hub, Supervisor(ready_timeout=60.0) as sup:
        bus_args = ["-i", "rig_hub", "-c", hub.channel]
        tcu = sup.start_rig("rig tcu", ["tcu", *bus_args, "--clock", "lockstep", "--seed", "3"])
        for name, feedback in (
            ("pi", "sensor"),
            ("ilc", "sensor"),
            ("mpc", "sensor"),
            ("mpc", "observer"),
        ):
            out = isolated / f"{name}-{feedback}.json"
            done = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "rig",
                    "control",
                    "upshift",
                    "--controller",
                    name,
                    "--feedback",
                    feedback,
                    "-o",
                    str(out),
                    *bus_args,
                    "--no-progress",
                ],
                capture_output=True,
                text=True,
                timeout=180,
            )
            assert done.returncode == 0, done.stderr
            doc = json.loads(out.read_text())
            assert doc["controller"] == name and doc["feedback"] == feedback
            assert doc["bus"].startswith("loopback hub") and len(doc["dbc"]["sha256"]) == 64
            assert doc["metrics"]["failsafe_steps"] == 0 and doc["metrics"]["rmse_bar"] < 1.5
            assert len(doc["per_step"]["p_meas"]) == doc["steps"]
        assert sup.stop(tcu) == 0


@pytest.mark.slow
def test_realtime_loss_of_a_stopped_tcu_process_is_the_safe_duty(isolated):
    """A realtime ``rig tcu`` stopped (SIGSTOP) mid-run: safe duty, said and counted, resumed."""
    out = isolated / "rt.json"
    with HubProcess() as hub, Supervisor(ready_timeout=60.0) as sup:
        bus_args = ["-i", "rig_hub", "-c", hub.channel]
        tcu = sup.start_rig("rig tcu", ["tcu", *bus_args, "--clock", "realtime", "--seed", "3"])
        control = sup.start_rig(
            "rig control",
            [
                "control",
                "shifts",
                "--duration",
                "4",
                "--clock",
                "realtime",
                "-o",
                str(out),
                *bus_args,
                "--no-progress",
            ],
        )
        time.sleep(1.5)
        tcu.signal_group(signal.SIGSTOP)
        time.sleep(0.5)
        tcu.signal_group(signal.SIGCONT)
        assert control.popen.wait(60) == 0, control.output()
        results = control.events("result")
        assert sup.stop(tcu) == 0
    said = "\n".join(control.output())
    assert "safe duty SOL 0 %" in said and "feedback back, control resumes" in said
    doc = json.loads(out.read_text())
    failsafe = np.array(doc["per_step"]["failsafe"]) > 0
    sol = np.array(doc["per_step"]["sol_duty"])
    assert doc["failsafe_events"] >= 1 and failsafe.sum() == doc["metrics"]["failsafe_steps"] > 0
    assert np.all(sol[failsafe] == SAFE_SOL)
    assert not failsafe[-50:].any()  # control resumed
    assert control.ready_event is not None  # started through its rig.status ready report
    assert results and results[-1].fields["failsafe_steps"] == doc["failsafe_steps"]
