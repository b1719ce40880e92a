"""``rig observe`` as a separate process over the loopback hub, and replay into it."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest

from rig.bus.hub_process import HubProcess
from rig.codec import Codec
from rig.ident import CombinedModel, DelayStructure, NarxModel, Normalisation, save_model
from rig.observer import load_observer, load_observer_model, observe_frames
from rig.vocab import STEP_S

pytestmark = pytest.mark.slow


def narx(seed: int, na: int, nb: int, y_mean: float) -> NarxModel:
    rng = np.random.default_rng(seed)
    structure = DelayStructure(na, nb, 1, 1)
    norm = Normalisation(np.array([50.0]), np.array([20.0]), y_mean, 2.0)
    return NarxModel(
        structure,
        norm,
        STEP_S,
        rng.normal(0, 0.3, (3, structure.d)),
        rng.normal(0, 0.1, 3),
        rng.normal(0, 0.5, 3),
        0.0,
    )


def combined(seed: int) -> CombinedModel:
    return CombinedModel(narx(seed, 4, 3, 7.0), narx(seed + 1, 3, 2, 3.0))


@pytest.fixture
def hub():
    with HubProcess() as running:
        yield running


@pytest.fixture
def models_dir(tmp_path):
    directory = tmp_path / "models"
    save_model(combined(1), directory / "combined.npz")
    return directory


class Daemon:
    """A ``rig observe`` child process; stderr goes to a file we can poll."""

    def __init__(self, channel: str, models: Path, workdir: Path, env: dict | None = None) -> None:
        self.stderr_path = workdir / "observe.stderr"
        with self.stderr_path.open("wb") as err:
            self.process = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "rig",
                    "observe",
                    "-i",
                    "rig_hub",
                    "-c",
                    channel,
                    "--models",
                    str(models),
                ],
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=err,
                env=None if env is None else {**os.environ, **env},
            )
        self.wait_for("observing on")

    def text(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    def wait_for(self, needle: str, timeout: float = 60.0, count: int = 1) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            text = self.text()
            if text.count(needle) >= count:
                return text
            if self.process.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(
            f"no {needle!r} from rig observe (rc {self.process.poll()}):\n{self.text()}"
        )

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
        self.process.wait(10)


@pytest.fixture
def daemon(hub, models_dir, tmp_path):
    running = Daemon(hub.channel, models_dir, tmp_path)
    try:
        yield running
    finally:
        running.close()


def plant_like(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    k = np.arange(n)
    pcsv = np.round(np.clip(20 + 8 * np.sin(k / 37) + rng.normal(0, 1, n), 10, 30), 2)
    sol = np.round(np.clip(60 + 35 * np.sin(k / 23), 0, 100), 2)
    y = np.round(3 + 2.5 * np.sin(k / 29) + rng.normal(0, 0.05, n), 3)
    return pcsv, sol, y


class Rig:
    """The test's bus client: sends steps lockstep-style and records everything the hub delivers."""

    def __init__(self, channel: str) -> None:
        self.codec = Codec()
        self.bus = can.Bus(interface="rig_hub", channel=channel, receive_own_messages=True)
        self.obs_id = self.codec.frame_id("OBS_Pressure")
        self.status_id = self.codec.frame_id("OBS_Status")
        self.seen: list[can.Message] = []

    def power_up(self) -> None:
        """Announce a lockstep TCU, as `rig tcu --clock lockstep` does when it starts."""
        self.bus.send(self.codec.encode("TCU_Status", {"Clock_Mode": 1}))

    def step(
        self, tick: int, pcsv: float, sol: float, p_eff: float, timeout: float = 5.0
    ) -> can.Message:
        self.bus.send(
            self.codec.encode("HIL_DutyCmd", {"PCSV_Duty": pcsv, "SOL_Duty": sol, "Cmd_Tick": tick})
        )
        self.bus.send(
            self.codec.encode("TCU_Pressure", {"P_Eff": p_eff, "P_Line": 6.0, "Step_Tick": tick})
        )
        return self.wait_for(self.obs_id, timeout)

    def wait_for(self, frame_id: int, timeout: float) -> can.Message:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            msg = self.bus.recv(timeout=0.1)
            if msg is not None:
                self.seen.append(msg)
                if msg.arbitration_id == frame_id:
                    return msg
        raise AssertionError(f"no frame 0x{frame_id:X} within {timeout} s")

    def inputs(self) -> list[can.Message]:
        return [m for m in self.seen if m.arbitration_id not in (self.obs_id, self.status_id)]

    def close(self) -> None:
        self.bus.shutdown()


@pytest.fixture
def rig_client(hub):
    client = Rig(hub.channel)
    client.power_up()
    try:
        yield client
    finally:
        client.close()


def decoded(codec: Codec, frames: list[can.Message], name: str) -> list[dict]:
    frame_id = codec.frame_id(name)
    return [codec.decode(m).signals for m in frames if m.arbitration_id == frame_id]


def on_the_wire(codec: Codec, estimates) -> list[dict]:
    """The offline estimates as they would be decoded from OBS_Pressure frames."""
    return [codec.decode(codec.encode("OBS_Pressure", e.signals())).signals for e in estimates]


def _estimate(run, i: int):
    from rig.observer import Estimate

    return Estimate(
        int(run.step_tick[i]),
        float(run.timestamp[i]),
        float(run.p_eff[i]),
        float(run.p_eff_model[i]),
        bool(run.pred_valid[i]),
        float(run.p_eff_pred[i]),
        bool(run.sim_valid[i]),
        float(run.p_eff_sim[i]),
        float(run.residual[i]),
    )


def wire(run) -> list[dict]:
    return on_the_wire(Codec(), [_estimate(run, i) for i in range(len(run.p_eff))])


def test_daemon_publishes_offline_predictions_counts_rejects_and_reports_status(
    daemon, rig_client, models_dir
):
    bad = rig_client.codec.encode("TCU_Pressure", {"P_Eff": 1.0, "Step_Tick": 0}, counter=9)
    bad.data[4] ^= 0x55  # CRC fails
    rig_client.bus.send(bad)
    rig_client.bus.send(
        can.Message(
            arbitration_id=rig_client.codec.frame_id("HIL_DutyCmd"),
            data=b"\x00\x01",
            is_extended_id=False,
        )
    )  # DLC 2
    pcsv, sol, y = plant_like(150)
    obs = [rig_client.step(k, pcsv[k], sol[k], y[k]) for k in range(150)]
    live = decoded(rig_client.codec, obs, "OBS_Pressure")
    assert sum(s["Pred_Valid"] and s["Sim_Valid"] for s in live) > 100
    offline = observe_frames(rig_client.inputs(), load_observer_model(models_dir))
    assert offline.stats.rejected == {"crc": 1, "dlc": 1}
    assert live == wire(offline)
    status = rig_client.codec.decode(rig_client.wait_for(rig_client.status_id, timeout=3.0)).signals
    assert (
        status["Frames_Processed"] == 301 and status["Frames_Rejected"] == 2 and status["Gaps"] == 0
    )
    assert status["Latency_P99"] > 0


def test_status_gaps_count_tick_gaps_and_stale_commands(daemon, rig_client, models_dir):
    pcsv, sol, y = plant_like(60)
    for k in range(40):
        rig_client.step(k, pcsv[k], sol[k], y[k])
    rig_client.bus.send(  # step 40 without its command: stale
        rig_client.codec.encode("TCU_Pressure", {"P_Eff": y[40], "P_Line": 6.0, "Step_Tick": 40})
    )
    rig_client.wait_for(rig_client.obs_id, 5.0)
    for k in range(42, 60):  # step 41 never comes: a gap
        rig_client.step(k, pcsv[k], sol[k], y[k])
    offline = observe_frames(rig_client.inputs(), load_observer_model(models_dir))
    assert (offline.stats.gaps, offline.stats.stale) == (1, 1)
    status = rig_client.codec.decode(rig_client.wait_for(rig_client.status_id, timeout=3.0)).signals
    assert status["Gaps"] == offline.stats.out_of_order == 2


def test_sighup_reloads_good_models_keeps_old_ones_on_a_bad_file_and_sigterm_stops(
    daemon, rig_client, models_dir
):
    pcsv, sol, y = plant_like(120)
    for k in range(40):
        rig_client.step(k, pcsv[k], sol[k], y[k])
    save_model(combined(7), models_dir / "combined.npz")
    daemon.process.send_signal(signal.SIGHUP)
    daemon.wait_for("reloaded the models")
    after_good = [rig_client.step(k, pcsv[k], sol[k], y[k]) for k in range(40, 80)]
    (models_dir / "combined.npz").write_bytes(b"not a model at all")
    daemon.process.send_signal(signal.SIGHUP)
    text = daemon.wait_for("reload failed, keeping the current models")
    assert "combined.npz" in text.split("reload failed", 1)[1].splitlines()[0]
    after_bad = [rig_client.step(k, pcsv[k], sol[k], y[k]) for k in range(80, 120)]
    # Both swaps are seamless (the new model is warmed up on the history), and the bad
    # file changed nothing: one-step predictions are those of the model loaded first.
    live = decoded(rig_client.codec, after_good + after_bad, "OBS_Pressure")
    assert all(s["Pred_Valid"] and s["Sim_Valid"] for s in live)
    reference = wire(observe_frames(rig_client.inputs(), combined(7)))[80:]
    assert [(s["P_Eff_Pred"], s["Residual"]) for s in live[40:]] == [
        (s["P_Eff_Pred"], s["Residual"]) for s in reference
    ]
    daemon.process.send_signal(signal.SIGTERM)
    assert daemon.process.wait(15) == 0
    text = daemon.text()
    assert "stopped: frames processed 241" in text and "Traceback" not in text


def test_bad_models_dir_is_a_one_line_error(tmp_path, hub):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "rig",
            "observe",
            "-i",
            "rig_hub",
            "-c",
            hub.channel,
            "--models",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"rig observe: error: {tmp_path}: no combined.npz, nor mpc.npz and apc.npz "
        "(train them with `rig identify`)"
    ]


def test_bus_loss_reconnects(tmp_path, models_dir):
    hub = HubProcess()
    try:
        running = Daemon(hub.channel, models_dir, tmp_path)
        try:
            hub.kill()
            running.wait_for("bus lost")
            running.wait_for("retrying in")
            restarted = HubProcess(port=hub.port)
            try:
                running.wait_for("observing on", count=2, timeout=30)
                client = Rig(restarted.channel)
                try:
                    # The hub may register the daemon's new connection a moment after it
                    # logs; an unanswered step is retried (a repeated tick is only a gap).
                    answered = False
                    for attempt in range(10):
                        try:
                            client.power_up()
                            client.step(attempt, 20.0, 50.0, 3.0, timeout=1.0)
                            answered = True
                            break
                        except AssertionError:
                            continue
                    assert answered
                finally:
                    client.close()
            finally:
                restarted.kill()
        finally:
            running.close()
    finally:
        hub.kill()


def test_replaying_a_campaign_log_into_the_live_observer_gives_the_offline_predictions(
    tmp_path, hub, models_dir
):
    campaign = subprocess.run(
        [
            sys.executable,
            "-m",
            "rig",
            "campaign",
            "-o",
            str(tmp_path / "campaign"),
            "--presets",
            "combined",
            "-i",
            "rig_hub",
            "-c",
            hub.channel,
            "--no-progress",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert campaign.returncode == 0, campaign.stderr
    log = tmp_path / "campaign" / "combined.log"
    offline = observe_log_cli(log, models_dir, tmp_path / "report")
    running = Daemon(hub.channel, models_dir, tmp_path)
    listener = Rig(hub.channel)
    try:
        # Probe until the daemon answers, so both clients are surely on the hub. Counter 14 and
        # tick 65000 make the replay's first frame a counter skip and a gap: a fresh start.
        answered = False
        for attempt in range(20):
            # A fresh counter each time: a repeated one would be rejected, not answered.
            probe = listener.codec.encode(
                "TCU_Pressure",
                {"P_Eff": 0.0, "Step_Tick": 65000 + attempt},
                counter=(14 + attempt) % 16,
            )
            listener.bus.send(probe)
            try:
                listener.wait_for(listener.obs_id, timeout=1.0)
                answered = True
                break
            except AssertionError:
                continue
        assert answered, running.text()
        time.sleep(0.5)  # answers to earlier probes still on their way are drained below
        while listener.bus.recv(timeout=0.1) is not None:
            pass
        listener.seen.clear()
        replay = subprocess.run(
            [sys.executable, "-m", "rig", "replay", str(log), "-i", "rig_hub", "-c", hub.channel],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert replay.returncode == 0, replay.stderr
        from rig.logio import read_frames

        assert f"replayed {sum(1 for _ in read_frames(log))} frames over" in replay.stderr
        expected = len(offline.p_eff)
        live = []
        deadline = time.monotonic() + 30
        while len(live) < expected and time.monotonic() < deadline:
            msg = listener.bus.recv(timeout=0.2)
            if msg is not None and msg.arbitration_id == listener.obs_id:
                live.append(listener.codec.decode(msg).signals)
        running.process.send_signal(signal.SIGTERM)
        assert running.process.wait(15) == 0
    finally:
        listener.close()
        running.close()
    assert len(live) == expected == 3000, running.text()
    assert live == wire(offline)


def observe_log_cli(log: Path, models: Path, report: Path):
    """``rig observe --log`` as a user runs it, and the same run in-process for its estimates."""
    from rig.observer import observe_log

    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "rig",
            "observe",
            "--log",
            str(log),
            "--models",
            str(models),
            "--report",
            str(report),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    import json

    metrics = json.loads((report / "metrics.json").read_text())
    assert set(metrics) == {"combined"} and set(metrics["combined"]["rnn"]) == {
        "one_step",
        "free_run",
    }
    assert (report / "combined_observer.png").stat().st_size > 0
    run = observe_log(log, load_observer_model(models))
    assert metrics["combined"]["rnn"] == run.metrics()
    return run


def test_an_exception_while_handling_a_frame_is_counted_and_the_daemon_goes_on(
    hub, rig_client, models_dir
):
    from rig.observer import ObserverDaemon

    daemon = ObserverDaemon(
        lambda: can.Bus(interface="rig_hub", channel=hub.channel), load_observer, models_dir
    )
    feed, calls = daemon.observer.feed, []

    def failing_once(msg):
        calls.append(msg)
        if len(calls) == 9:  # a bug hit by one frame, in the middle of the run
            raise RuntimeError("bug in a listener")
        return feed(msg)

    daemon.observer.feed = failing_once
    thread = threading.Thread(target=daemon.run, daemon=True)
    thread.start()
    try:
        time.sleep(0.5)  # the daemon's bus session is up
        pcsv, sol, y = plant_like(30)
        rig_client.power_up()
        answered = []
        for k in range(30):
            # The frame the bug hit gets no answer.
            with contextlib.suppress(AssertionError):
                answered.append(rig_client.step(k, pcsv[k], sol[k], y[k], timeout=2.0))
        assert daemon.stats.errors == 1
        assert len(answered) == 29 and thread.is_alive()
    finally:
        daemon.stop()
        thread.join(10)
    assert not thread.is_alive()


def _zero_input_std(models_dir: Path) -> None:
    """Overwrite the models with ones whose APC input standard deviation is 0 (16.3)."""
    from rig.ident.modelfile import _checksum

    path = models_dir / "combined.npz"
    save_model(combined(9), path)
    with np.load(path, allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    header = json.loads(arrays.pop("header").tobytes())
    header["parts"]["apc"]["normalisation"]["u_std"] = [0.0]
    header["arrays_sha256"] = _checksum(arrays)
    np.savez(path, header=np.frombuffer(json.dumps(header).encode(), np.uint8), **arrays)


def test_sighup_with_a_zero_std_or_a_rejected_model_keeps_the_old_ones_and_reports_status(
    hub, rig_client, models_dir, tmp_path
):
    """16.3: the observer logged "reloaded", then died of a ZeroDivisionError in the swap. Both
    files are refused at load now, with one line naming file and field (or check); ready and
    result go to the supervisor's status file."""
    from rig.ident.modelfile import Rejection
    from rig.status import read_events

    status_file = tmp_path / "status.jsonl"
    daemon = Daemon(hub.channel, models_dir, tmp_path, env={"RIG_STATUS_FILE": str(status_file)})
    try:
        (ready,) = read_events(status_file)
        assert ready.event == "ready" and ready.pid == daemon.process.pid
        assert ready.fields["models"] == str(models_dir) and ready.fields["bus"]
        rig_client.power_up()  # again: the daemon started after the client's first one
        pcsv, sol, y = plant_like(120)
        live = [rig_client.step(k, pcsv[k], sol[k], y[k]) for k in range(40)]
        _zero_input_std(models_dir)
        daemon.process.send_signal(signal.SIGHUP)
        text = daemon.wait_for("reload failed, keeping the current models")
        line = text.split("reload failed", 1)[1].splitlines()[0]
        assert "combined.npz" in line and "parts.apc.normalisation.u_std[0]" in line
        live += [rig_client.step(k, pcsv[k], sol[k], y[k]) for k in range(40, 80)]
        rejection = Rejection("free_run_fit", "fit 12 % below the bar")
        save_model(combined(9), models_dir / "combined.npz", rejected=rejection)
        daemon.process.send_signal(signal.SIGHUP)
        text = daemon.wait_for("reload failed, keeping the current models", count=2)
        line = text.split("reload failed")[2].splitlines()[0]
        assert "combined.npz" in line and "free_run_fit" in line
        live += [rig_client.step(k, pcsv[k], sol[k], y[k]) for k in range(80, 120)]
        daemon.process.send_signal(signal.SIGTERM)
        assert daemon.process.wait(15) == 0
    finally:
        daemon.close()
    text = daemon.text()
    assert "Traceback" not in text and "reloaded the models" not in text
    signals = decoded(rig_client.codec, live, "OBS_Pressure")
    reference = wire(observe_frames(rig_client.inputs(), combined(1)))
    assert [(s["P_Eff_Pred"], s["Residual"]) for s in signals] == [
        (s["P_Eff_Pred"], s["Residual"]) for s in reference
    ]
    events = read_events(status_file)
    assert [e.event for e in events] == ["ready", "result"]
    stats = events[-1].fields["stats"]
    assert stats["processed"] == 241 and stats["estimates"] == 120 and stats["gaps"] == 0
    assert stats["reloads"] == 0 and stats["failed_reloads"] == 2 and stats["failed_swaps"] == 0
    assert stats["latency_count"] == 120 and stats["latency_p99_us"] > 0


def test_a_rejected_model_stops_rig_observe_with_one_line(tmp_path, hub):
    from rig.ident.modelfile import Rejection

    path = save_model(combined(1), tmp_path / "combined.npz", rejected=Rejection("gate", "why"))
    proc = subprocess.run(
        [
            sys.executable,
            *("-m", "rig", "observe", "-i", "rig_hub", "-c", hub.channel),
            "--models",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"rig observe: error: {path}: rejected by the identifier's gate check (why); not loaded"
    ]


def test_a_swap_that_fails_keeps_the_old_model_and_logs_one_line(models_dir, caplog):
    """Whatever a loaded model does wrong while it is swapped in, the daemon keeps its model."""
    from rig.observer import ObserverDaemon, ObserverModels

    class Broken:
        prefilter = None

        def predictor(self):
            raise ZeroDivisionError("float division by zero")

    daemon = ObserverDaemon(lambda: None, load_observer, models_dir)
    before = daemon.observer.model
    with caplog.at_level("ERROR", logger="rig.observer"):
        daemon._swap(ObserverModels(Broken(), None, ""))  # type: ignore[arg-type]
    assert daemon.observer.model is before and daemon.failed_swaps == 1
    (record,) = [r for r in caplog.records if r.levelname == "ERROR"]
    assert "keeping the current ones: ZeroDivisionError" in record.getMessage()
    assert record.exc_info is None
