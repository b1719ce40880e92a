"""rig.monitor: the decoded view, its reject counts, and ``rig monitor`` on a replayed log."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import can
import pytest

from rig.codec import Codec
from rig.monitor import BusView, sparkline
from rig.status import STATUS_FILE_ENV, last_event
from rig.vocab import COMMAND, OBSERVED, PRESSURE, STATUS, STEP_S

STEPS = 200
RIG = (sys.executable, "-m", "rig")


@pytest.fixture(scope="module")
def codec():
    return Codec()


def traffic(codec, steps=STEPS, t0=1000.0):
    """Valid rig traffic: commands, answers and observer output every step, status every 10."""
    out = []
    for k in range(steps):
        ts = t0 + k * STEP_S
        for name, signals, dt in (
            (COMMAND, {"PCSV_Duty": 10 + k * 0.05, "SOL_Duty": 50.0, "Cmd_Tick": k}, 0.0),
            (PRESSURE, {"P_Eff": k * 0.01, "P_Line": 8.0, "Step_Tick": k}, 0.0004),
            (
                OBSERVED,
                {"P_Eff_Pred": k * 0.01, "P_Eff_Sim": k * 0.009, "Pred_Valid": 1, "Sim_Valid": 1},
                0.0008,
            ),
        ):
            msg = codec.encode(name, signals)
            msg.timestamp = ts + dt
            out.append(msg)
        if k % 10 == 0:
            msg = codec.encode(STATUS, {"Plant_Time": k * STEP_S, "Oil_Temp": 40})
            msg.timestamp = ts + 0.0006
            out.append(msg)
    return out


def corrupt(codec, timestamp):
    """One bad frame of each kind: CRC, DLC, range, unknown id, extended id."""
    bad_crc = codec.encode(PRESSURE, {"P_Eff": 1.0})
    bad_crc.data[0] ^= 0xFF
    short = codec.encode(PRESSURE, {"P_Eff": 1.0})
    short = can.Message(
        arbitration_id=short.arbitration_id, data=short.data[:4], is_extended_id=False
    )
    out_of_range = codec.encode(COMMAND, {"PCSV_Duty": 200.0}, check_range=False)
    unknown = can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False)
    extended = can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=True)
    frames = [bad_crc, short, out_of_range, unknown, extended]
    for i, msg in enumerate(frames):
        msg.timestamp = timestamp + i * 1e-5
    return frames


def test_malformed_frames_are_counted_by_message_and_reason_not_fatal(codec):
    view = BusView(codec)
    view.feed_all(corrupt(codec, 1.0))
    error = can.Message(
        arbitration_id=0x200, is_extended_id=False, is_error_frame=True, timestamp=1.1
    )
    remote = can.Message(
        arbitration_id=0x200, is_extended_id=False, is_remote_frame=True, dlc=8, timestamp=1.2
    )
    view.feed_all([error, remote])
    good = traffic(codec, steps=3)
    view.feed_all(good)
    pressure, command = view.messages[PRESSURE], view.messages[COMMAND]
    assert pressure.rejects == {"crc": 1, "dlc": 2}
    assert command.rejects == {"range": 1}
    assert view.unknown == {0x123: 1, 0x100: 1, 0x200: 1}
    assert view.frames == 7 + len(good)
    assert pressure.signals["Step_Tick"] == 2 and command.signals["Cmd_Tick"] == 2
    text = "\n".join(view.lines(width=200))
    assert "TCU_Pressure 0x200  6 frames" in text
    assert "rejects crc 1 dlc 2 range 0 malformed 0" in text
    assert "not in the matrix: 3 frames" in text


def test_a_decoder_exception_is_counted_as_malformed(codec, monkeypatch):
    view = BusView(codec)

    def broken(msg):
        raise ValueError("bad bits")

    monkeypatch.setattr(view.codec, "decode", broken)
    view.feed_all(traffic(codec, steps=2))
    assert view.messages[COMMAND].rejects == {"malformed": 2}
    assert view.messages[COMMAND].signals == {}


def test_counter_gaps_and_repeats_are_counted(codec):
    view = BusView(codec)
    frames = [m for m in traffic(codec, steps=6) if codec.message_name(m.arbitration_id) == COMMAND]
    view.feed_all([frames[0], frames[1], frames[1], frames[4], frames[5]])
    stats = view.messages[COMMAND]
    assert (stats.repeats, stats.counter_gaps, stats.frames_lost) == (1, 1, 2)


def test_sparkline_scales_between_min_and_max():
    assert sparkline([0, 1, 2, 3, 4, 5, 6, 7], 8) == "▁▂▃▄▅▆▇█"
    assert sparkline([5.0] * 10, 4) == "▁▁▁▁"
    assert sparkline(range(100), 10, levels="ab") == "aaaaabbbbb"
    assert sparkline([], 10) == ""


def test_traces_show_duties_pressures_and_observer_output(codec):
    view = BusView(codec)
    view.feed_all(traffic(codec, steps=50))
    lines = view.lines(width=120, unicode=False)
    traces = {line.split()[0]: line for line in lines if line.startswith("  ")}
    for name in ("PCSV_Duty", "SOL_Duty", "P_Eff", "P_Line", "P_Eff_Pred", "P_Eff_Sim"):
        assert name in traces
    assert traces["P_Eff"].endswith("0.490 bar [0.000..0.490]")
    assert traces["PCSV_Duty"].endswith("12.45 % [10.00..12.45]")


# -- rig monitor as a process, on a log played back with rig replay over the loopback hub --


def wait_for(predicate, timeout, what):
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def signal_value(text, message, signal):
    block = text.split(f"\n{message} 0x", 1)[1].split("\n", 2)[1]
    return re.search(rf"\b{signal} (\S+)", block).group(1)


@pytest.fixture(scope="module")
def hub():
    from rig.bus.hub_process import HubProcess

    with HubProcess() as process:
        yield process


def test_rig_monitor_shows_a_replayed_log_decoded_with_its_rejects(tmp_path, codec, hub):
    frames = traffic(codec)
    frames[300:300] = corrupt(codec, frames[299].timestamp + 1e-4)
    log = tmp_path / "run.log"
    with can.Logger(str(log)) as writer:
        for msg in frames:
            writer(msg)
    status = tmp_path / "monitor.status"
    env = {**os.environ, STATUS_FILE_ENV: str(status)}
    witness = can.Bus(interface="rig_hub", channel=hub.channel)
    monitor = subprocess.Popen(
        [*RIG, "monitor", "-i", "rig_hub", "-c", hub.channel, "--plain", "--duration", "120"],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    seen = []
    try:
        wait_for(lambda: last_event(status, "ready") is not None, 60, "the monitor to be ready")
        replay = subprocess.run(
            [*RIG, "replay", str(log), "-i", "rig_hub", "-c", hub.channel, "--speed", "4"],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert replay.returncode == 0, replay.stderr
        while (msg := witness.recv(timeout=1.0)) is not None:
            seen.append(msg)
        # The hub relays every frame to the monitor as to the witness; SIGTERM ends the
        # monitor, which takes what has arrived and prints its snapshot.
        monitor.send_signal(signal.SIGTERM)
        out, err = monitor.communicate(timeout=60)
    finally:
        monitor.kill()
        monitor.wait()
        witness.shutdown()
    assert monitor.returncode == 0, err
    assert "Traceback" not in err
    # The monitor is passive: the bus carried the replayed frames and nothing else.
    assert len(seen) == len(frames)

    last = STEPS - 1
    assert f"{len(frames)} frames" in out.splitlines()[0]
    assert "0 dropped by the monitor" in out.splitlines()[0]
    assert f"\nHIL_DutyCmd 0x100  {STEPS + 1} frames" in out
    assert f"\nTCU_Pressure 0x200  {STEPS + 2} frames" in out
    assert signal_value(out, COMMAND, "PCSV_Duty") == f"{10 + last * 0.05:.2f}"
    assert signal_value(out, COMMAND, "Cmd_Tick") == str(last)
    assert signal_value(out, PRESSURE, "P_Eff") == f"{last * 0.01:.3f}"
    assert signal_value(out, PRESSURE, "P_Line") == "8.000"
    assert signal_value(out, OBSERVED, "P_Eff_Sim") == f"{last * 0.009:.3f}"
    assert signal_value(out, OBSERVED, "Pred_Valid") == "Valid"
    assert signal_value(out, STATUS, "Oil_Temp") == "40"
    command_line = next(line for line in out.splitlines() if line.startswith(COMMAND))
    pressure_line = next(line for line in out.splitlines() if line.startswith(PRESSURE))
    assert "rejects crc 0 dlc 0 range 1 malformed 0" in command_line
    assert "rejects crc 1 dlc 1 range 0 malformed 0" in pressure_line
    assert "counter gaps 0 lost 0 repeats 0" in command_line
    assert "not in the matrix: 2 frames (0x123 x1, 0x100 x1)" in out

    result = last_event(status, "result")
    assert result is not None
    fields = result.fields
    assert fields["received"] == len(frames) and fields["dropped"] == 0
    assert fields["messages"][PRESSURE]["rejects"] == {"crc": 1, "dlc": 1}
    assert fields["messages"][PRESSURE]["last"]["Step_Tick"] == last
    assert fields["cpu_s"] >= 0.0


def test_rig_monitor_stops_after_its_duration_with_a_snapshot(hub):
    proc = subprocess.run(
        [*RIG, "monitor", "-i", "rig_hub", "-c", hub.channel, "--duration", "0.5"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()  # not a terminal: the plain snapshot
    assert lines[0].startswith(f"rig monitor on loopback hub {hub.channel}: ")
    assert "HIL_DutyCmd 0x100  0 frames" in proc.stdout
    assert "    (no valid frame)" in lines


def test_rig_monitor_without_a_bus_is_a_one_line_error(isolated):
    proc = subprocess.run(
        [*RIG, "monitor", "--plain", "--duration", "1"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 3
    assert proc.stderr.strip().startswith("rig monitor: error: no CAN bus configured")
    assert "\n" not in proc.stderr.strip()
