"""The detector inside ``rig observe``: the calibration in the models directory, ``OBS_Fault``
on the bus, and the same alarms live (a recorded faulty log replayed into the daemon) as
offline (``rig observe --log``)."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

import rig
from rig.bus.hub_process import HubProcess
from rig.campaign import Supervisor
from rig.codec import Codec
from rig.diagnosis import Calibration, experiment_frames
from rig.diagnosis.calfile import CALIBRATION_FILE
from rig.logio.sidecar import write_sidecar
from rig.logio.writers import open_writer
from rig.observer import load_observer, observe_log
from rig.profiles import build_profile

pytestmark = pytest.mark.slow

NO_CALIBRATION = "no detector calibration"


def rig_cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "rig", *args], capture_output=True, text=True, timeout=timeout
    )


def write_log(path: Path, frames, meta: dict | None = None) -> Path:
    with open_writer(path) as writer:
        for msg in frames:
            writer.on_message_received(msg)
    write_sidecar(path, meta or {})
    return path


@pytest.fixture(scope="module")
def healthy_logs(tmp_path_factory) -> list[Path]:
    """Healthy lockstep traffic (in-process TCU core and exciter frames), three seeds."""
    out = tmp_path_factory.mktemp("healthy")
    profile = build_profile("apc-step", duration=12.0)
    return [
        write_log(out / f"seed{s}.log", experiment_frames(profile, seed=s)[0]) for s in range(4)
    ]


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory, healthy_logs) -> Path:
    """The shipped models, calibrated by ``rig observe --calibrate`` on three healthy logs."""
    models = tmp_path_factory.mktemp("calibrated") / "models"
    models.mkdir()
    shutil.copy(rig.MODELS_DIR / "combined.npz", models / "combined.npz")
    proc = rig_cli("observe", "--models", str(models), "--calibrate", *map(str, healthy_logs[:3]))
    assert proc.returncode == 0, proc.stderr
    assert "stated false-alarm rate" in proc.stderr
    return models


@pytest.fixture
def hub():
    with HubProcess() as running:
        yield running


def observe_offline(log: Path, models: Path, report: Path) -> tuple[dict, str]:
    """``rig observe --log --report`` as a user runs it: its diagnosis.json and stderr."""
    proc = rig_cli("observe", "--log", str(log), "--models", str(models), "--report", str(report))
    assert proc.returncode == 0, proc.stderr
    diagnosis = report / "diagnosis.json"
    return (json.loads(diagnosis.read_text()) if diagnosis.exists() else {}), proc.stderr


class Daemon:
    """A ``rig observe`` child on the hub; stderr goes to a file we can poll."""

    def __init__(self, channel: str, models: Path, workdir: Path) -> None:
        self.stderr_path = workdir / "observe.stderr"
        bus_flags = ["-i", "rig_hub", "-c", channel]
        with self.stderr_path.open("wb") as err:
            self.process = subprocess.Popen(
                [sys.executable, "-m", "rig", "observe", "--models", str(models), *bus_flags],
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=err,
            )
        self.wait_for("observing on")

    def text(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    def wait_for(self, needle: str, count: int = 1, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.text().count(needle) >= count:
                return
            if self.process.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"no {needle!r} from rig observe:\n{self.text()}")

    def stop(self) -> None:
        self.process.send_signal(signal.SIGTERM)
        assert self.process.wait(15) == 0, self.text()

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
        self.process.wait(10)


def collect(bus: can.BusABC, frame_id: int, expected: int, timeout: float = 60.0) -> list[dict]:
    codec = Codec()
    out: list[dict] = []
    deadline = time.monotonic() + timeout
    while len(out) < expected and time.monotonic() < deadline:
        msg = bus.recv(timeout=0.2)
        if msg is not None and msg.arbitration_id == frame_id:
            out.append(codec.decode(msg).signals)
    return out


def raised(frames: list[dict]) -> list[tuple[int, int]]:
    """``(Step_Tick, Fault_Class)`` of every frame on which an alarm came up."""
    out, before = [], 0
    for signals in frames:
        if signals["Fault_Detected"] and not before:
            out.append((int(signals["Step_Tick"]), int(signals["Fault_Class"])))
        before = signals["Fault_Detected"]
    return out


def record_lockstep(channel: str, path: Path, faults: list[str]) -> Path:
    """``rig log`` of ``rig excite apc-step`` into ``rig tcu --clock lockstep --fault ...``."""
    bus = ["-i", "rig_hub", "-c", channel]
    with Supervisor() as supervisor:
        logger = supervisor.start_rig("rig log", ["log", "-o", str(path), *bus])
        specs = [word for spec in faults for word in ("--fault", spec)]
        tcu = supervisor.start_rig(
            "rig tcu", ["tcu", "--clock", "lockstep", "--seed", "3", *specs, *bus]
        )
        excite = rig_cli("excite", "apc-step", "--clock", "lockstep", "--no-progress", *bus)
        assert excite.returncode == 0, excite.stderr
        supervisor.stop(tcu)
        assert supervisor.stop(logger) == 0
    return path


def test_a_faulty_log_replayed_into_the_live_observer_gives_the_offline_alarms(
    tmp_path, hub, calibrated
):
    # rig tcu --fault with rig log: the log holds exactly the TCU's own frames, faults and all
    log = record_lockstep(
        hub.channel,
        tmp_path / "faulty.log",
        ["dropout:onset=6,duration=1", "repeat:onset=14,duration=1,magnitude=0.3"],
    )
    offline, stderr = observe_offline(log, calibrated, tmp_path / "report")
    assert NO_CALIBRATION not in stderr
    loaded = load_observer(calibrated)
    run = observe_log(log, loaded.model, calibration=loaded.calibration)
    assert offline["alarms"] == json.loads(json.dumps(run.alarm_records()))
    classes = {record["class"] for record in offline["alarms"]}
    assert "bus" in classes and classes & {"sensor", "actuator"}, offline  # both faults seen

    codec = Codec()
    listener = can.Bus(interface="rig_hub", channel=hub.channel)
    daemon = None
    try:
        daemon = Daemon(hub.channel, calibrated, tmp_path)  # after the listener: both are on
        replay = rig_cli("replay", str(log), "-i", "rig_hub", "-c", hub.channel)
        assert replay.returncode == 0, replay.stderr
        live = collect(listener, codec.frame_id("OBS_Fault"), len(run.step_tick))
        daemon.stop()
    finally:
        listener.shutdown()
        if daemon is not None:
            daemon.close()
    assert NO_CALIBRATION not in daemon.text()
    assert len(live) == len(run.step_tick)
    assert [int(s["Step_Tick"]) for s in live] == run.step_tick.tolist()
    assert [int(s["Fault_Class"]) for s in live] == run.fault_class.tolist()
    assert raised(live) == [
        (a["step_tick"], {"actuator": 1, "sensor": 2, "bus": 3}[a["class"]])
        for a in offline["alarms"]
    ]


def test_a_healthy_log_raises_no_alarm_with_a_calibration_made_on_healthy_data(
    tmp_path, calibrated, healthy_logs
):
    offline, _ = observe_offline(healthy_logs[3], calibrated, tmp_path / "report")
    assert offline["alarms"] == [] and offline["steps"] > 1000
    assert set(offline["steps_in_alarm"].values()) == {0}
    assert offline["calibration"]["training_hours"] > 0


def test_without_a_calibration_there_is_no_obs_fault_and_one_stderr_line(
    tmp_path, hub, healthy_logs
):
    models = tmp_path / "models"
    models.mkdir()
    shutil.copy(rig.MODELS_DIR / "combined.npz", models / "combined.npz")
    offline, stderr = observe_offline(healthy_logs[0], models, tmp_path / "report")
    assert offline == {} and stderr.count(NO_CALIBRATION) == 1
    codec = Codec()
    listener = can.Bus(interface="rig_hub", channel=hub.channel)
    daemon = None
    try:
        daemon = Daemon(hub.channel, models, tmp_path)
        frames = experiment_frames(build_profile("apc-step", duration=2.0))[0]
        sender = can.Bus(interface="rig_hub", channel=hub.channel)
        try:
            for msg in frames:
                sender.send(msg)
        finally:
            sender.shutdown()
        pressures = sum(m.arbitration_id == codec.frame_id("TCU_Pressure") for m in frames)
        seen = collect(listener, codec.frame_id("OBS_Pressure"), pressures)
        assert len(seen) == pressures
        time.sleep(0.3)  # an OBS_Fault sent after its OBS_Pressure would be here by now
        while (msg := listener.recv(timeout=0.1)) is not None:
            assert msg.arbitration_id != codec.frame_id("OBS_Fault")
        daemon.stop()
    finally:
        listener.shutdown()
        if daemon is not None:
            daemon.close()
    assert daemon.text().count(NO_CALIBRATION) == 1


def test_a_stale_or_bad_calibration_stops_rig_observe_with_one_line(tmp_path, calibrated, hub):
    other = tmp_path / "other"
    other.mkdir()
    shutil.copy(rig.MODELS_DIR / "combined.npz", other / "combined.npz")
    cal = Calibration.load(calibrated / CALIBRATION_FILE)
    cal.model_sha256 = "f" * 64  # made for other models
    cal.save(other / CALIBRATION_FILE)
    for args in (["--log", str(tmp_path / "none.log")], ["-i", "rig_hub", "-c", hub.channel]):
        proc = rig_cli("observe", "--models", str(other), *args, timeout=60)
        assert proc.returncode == 2
        (line,) = proc.stderr.strip().splitlines()
        assert f"{other / CALIBRATION_FILE}: field model_sha256: calibrated for other" in line
    cal.h1 = -1.0
    cal.save(other / CALIBRATION_FILE)
    proc = rig_cli("observe", "--models", str(other), "-i", "rig_hub", "-c", hub.channel)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"rig observe: error: {other / CALIBRATION_FILE}: field h1: must be positive, got -1.0"
    ]


def test_calibrate_refuses_faulty_logs_and_keeps_an_existing_calibration(
    tmp_path, calibrated, healthy_logs
):
    before = (calibrated / CALIBRATION_FILE).read_bytes()
    faulty = write_log(tmp_path / "faulty.log", [], {"faults": [{"kind": "leak"}]})
    proc = rig_cli("observe", "--models", str(calibrated), "--calibrate", str(faulty), "--force")
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"rig observe: error: {faulty}: its sidecar lists faults; calibrate on healthy logs only"
    ]
    proc = rig_cli("observe", "--models", str(calibrated), "--calibrate", str(healthy_logs[3]))
    assert proc.returncode == 2 and "exists (--force replaces it)" in proc.stderr
    assert (calibrated / CALIBRATION_FILE).read_bytes() == before


def test_sighup_keeps_models_and_calibration_on_a_bad_calibration_and_drops_diagnosis_without(
    tmp_path, hub, calibrated, healthy_logs
):
    models = tmp_path / "models"
    shutil.copytree(calibrated, models)
    codec = Codec()
    fault_id, pressure_id = codec.frame_id("OBS_Fault"), codec.frame_id("TCU_Pressure")
    frames = experiment_frames(build_profile("apc-step", duration=1.0))[0]
    pressures = sum(m.arbitration_id == pressure_id for m in frames)
    listener = can.Bus(interface="rig_hub", channel=hub.channel)
    sender = can.Bus(interface="rig_hub", channel=hub.channel)
    daemon = None

    def send_run() -> None:
        for msg in frames:
            sender.send(msg)

    try:
        daemon = Daemon(hub.channel, models, tmp_path)
        (models / CALIBRATION_FILE).write_bytes(b"not a model file")
        daemon.process.send_signal(signal.SIGHUP)
        daemon.wait_for("reload failed, keeping the current models")
        send_run()
        assert len(collect(listener, fault_id, pressures)) == pressures  # still diagnosing
        (models / CALIBRATION_FILE).unlink()
        daemon.process.send_signal(signal.SIGHUP)
        daemon.wait_for("no diagnosis")
        daemon.wait_for(NO_CALIBRATION)
        time.sleep(0.5)  # the swap happens between two frames: give it one
        while listener.recv(timeout=0.1) is not None:
            pass
        send_run()
        seen = collect(listener, fault_id, 1, timeout=2.0)
        daemon.stop()
    finally:
        listener.shutdown()
        sender.shutdown()
        if daemon is not None:
            daemon.close()
    assert seen == []
