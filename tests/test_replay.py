"""rig.replay: the playback schedule and the player, over python-can's virtual bus."""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
import threading

import can
import pytest

from rig.replay import Replayer, TimingReport, schedule
from rig.status import STATUS_FILE_ENV, last_event


def frames(times, ids=None):
    ids = ids or itertools.repeat(0x100)
    return [
        can.Message(arbitration_id=i, data=bytes([n % 256] * 8), timestamp=t)
        for n, (t, i) in enumerate(zip(times, ids, strict=False))
    ]


def offsets(items):
    return [round(offset, 9) for offset, _ in items]


def test_schedule_is_relative_to_first_frame():
    items = list(schedule([frames([100.0, 100.01, 100.5])]))
    assert offsets(items) == [0.0, 0.01, 0.5]


def test_speed_divides_offsets():
    assert offsets(schedule([frames([0.0, 1.0, 3.0])], speed=2.0)) == [0.0, 0.5, 1.5]
    with pytest.raises(ValueError):
        list(schedule([frames([0.0])], speed=0))


def test_skip_gaps_compresses_only_long_gaps():
    items = schedule([frames([0.0, 0.01, 5.0, 5.01, 5.02])], skip_gaps=0.5)
    assert offsets(items) == [0.0, 0.01, 0.51, 0.52, 0.53]


def test_only_filters_ids_and_restarts_origin_at_first_kept_frame():
    log = frames([0.0, 0.2, 0.3, 0.4], ids=[0x1, 0x2, 0x1, 0x2])
    items = list(schedule([log], arbitration_ids={0x2}))
    assert [m.arbitration_id for _, m in items] == [0x2, 0x2]
    assert offsets(items) == [0.0, 0.2]


def test_loops_follow_each_other_one_mean_interval_apart():
    log = frames([10.0, 10.1, 10.2])
    items = list(schedule([log, log, log]))
    assert offsets(items) == [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8]


def test_out_of_order_timestamps_never_go_back():
    assert offsets(schedule([frames([0.0, 0.2, 0.1, 0.3])])) == [0.0, 0.2, 0.2, 0.3]


def test_empty_pass_ends_the_schedule():
    assert list(schedule(itertools.repeat([]))) == []


def test_timing_report_measures_percentiles_and_drift():
    t = [i * 0.01 for i in range(1200)]
    drifting = TimingReport.from_samples(t, [1e-5 * x for x in t])
    assert drifting.drift == pytest.approx(1e-5)
    assert drifting.max_abs == pytest.approx(1e-5 * t[-1])
    steady = TimingReport.from_samples(t, [2e-5] * len(t))
    assert steady.drift == pytest.approx(0.0, abs=1e-12)
    assert steady.p99_abs == pytest.approx(2e-5)
    assert "p99 20 us" in steady.summary()
    assert TimingReport.from_samples([], []).frames == 0


@pytest.fixture
def virtual_pair():
    channel = f"replay-{threading.get_ident()}-{id(object())}"
    tx = can.Bus(interface="virtual", channel=channel)
    rx = can.Bus(interface="virtual", channel=channel)
    try:
        yield tx, rx
    finally:
        tx.shutdown()
        rx.shutdown()


def drain(bus):
    out = []
    while (msg := bus.recv(timeout=0)) is not None:
        out.append(msg)
    return out


def test_replayer_sends_every_frame_in_order(virtual_pair):
    tx, rx = virtual_pair
    log = frames([i * 0.002 for i in range(50)], ids=[0x100 + i % 3 for i in range(50)])
    report = Replayer(tx).play(schedule([log], speed=4.0))
    got = drain(rx)
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
        (m.arbitration_id, bytes(m.data)) for m in log
    ]
    assert report.frames == 50 and report.completed
    assert report.span == pytest.approx(49 * 0.002 / 4.0)
    # Every send happened at or after its own deadline (never early).
    assert report.mean >= 0.0


def test_replayer_stops_when_asked(virtual_pair):
    tx, _ = virtual_pair
    stop = threading.Event()
    stop.set()
    report = Replayer(tx, stop=stop).play(schedule([frames([0.0, 10.0])]))
    assert not report.completed
    assert report.frames <= 1


def test_send_failure_is_a_bus_error(virtual_pair):
    from rig.errors import BusError

    tx, _ = virtual_pair
    tx.shutdown()
    with pytest.raises(BusError, match="send failed after 0 replayed frames"):
        Replayer(tx).play(schedule([frames([0.0])]))


# -- the command line, in-process over the virtual bus -------------------------------------


def write_candump(path, messages):
    with can.Logger(str(path)) as writer:
        for msg in messages:
            writer(msg)
    return path


def rig_replay(*argv):
    from rig.cli import main

    return main(["replay", *map(str, argv)])


@pytest.fixture
def listener():
    channel = f"replay-cli-{id(object())}"
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        yield channel, bus
    finally:
        bus.shutdown()


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf", ".csv"])
def test_cli_replays_every_format_rig_log_writes(tmp_path, listener, suffix):
    channel, rx = listener
    log = frames([1.0 + i * 0.001 for i in range(20)], ids=[0x100, 0x200] * 10)
    path = write_candump(tmp_path / f"run{suffix}", log)
    assert rig_replay(path, "-i", "virtual", "-c", channel, "--speed", "5") == 0
    got = drain(rx)
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
        (m.arbitration_id, bytes(m.data)) for m in log
    ]


def test_cli_only_loop_and_skip_gaps(tmp_path, listener, caplog):
    from rig.codec import Codec

    codec = Codec()
    cmd_id, pressure_id = codec.frame_id("HIL_DutyCmd"), codec.frame_id("TCU_Pressure")
    times = [0.0, 0.001, 0.01, 0.011, 30.0, 30.001]
    log = frames(times, ids=[cmd_id, pressure_id] * 3)
    path = write_candump(tmp_path / "run.log", log)
    caplog.set_level("INFO", logger="rig.replay")
    code = rig_replay(
        path,
        "-i",
        "virtual",
        "-c",
        listener[0],
        "--only",
        "HIL_DutyCmd",
        "--loop",
        "2",
        "--skip-gaps",
        "0.05",
    )
    assert code == 0
    got = drain(listener[1])
    assert [m.arbitration_id for m in got] == [cmd_id] * 6
    assert [bytes(m.data) for m in got] == [bytes(log[i].data) for i in (0, 2, 4)] * 2
    assert "replayed 6 frames over" in caplog.text and "drift" in caplog.text


def test_cli_unknown_message_and_bad_file_are_one_line_errors(tmp_path, capsys):
    path = write_candump(tmp_path / "run.log", frames([0.0, 0.1]))
    assert rig_replay(path, "-i", "virtual", "-c", "x", "--only", "NoSuchMsg") == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("rig replay: error: --only: no message 'NoSuchMsg'") and "\n" not in err
    garbage = tmp_path / "bad.log"
    garbage.write_text("this is not a candump log\n")
    assert rig_replay(garbage, "-i", "virtual", "-c", "x") == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"rig replay: error: {garbage}") and "\n" not in err
    assert rig_replay(tmp_path / "missing.blf", "-i", "virtual", "-c", "x") == 2
    assert "no such log file" in capsys.readouterr().err


def test_cli_no_matching_frames_is_an_error(tmp_path, capsys):
    path = write_candump(tmp_path / "run.log", frames([0.0, 0.1], ids=[0x7FF, 0x7FF]))
    assert rig_replay(path, "-i", "virtual", "-c", "x", "--only", "HIL_DutyCmd") == 2
    assert "no frames matching --only HIL_DutyCmd to replay" in capsys.readouterr().err


# -- defects of the second wave (issue 16 item 12) ----------------------------------------


@pytest.mark.parametrize("bad", [float("inf"), float("nan"), float("-inf")])
def test_non_finite_timestamp_is_an_error_naming_the_log_and_frame(bad):
    from rig.errors import LogFormatError

    log = frames([0.0, 0.01, bad, 0.03])
    with pytest.raises(LogFormatError, match=r"^run\.csv: frame 3: timestamp .* is not finite$"):
        list(schedule([log], source="run.csv"))


@pytest.mark.parametrize("jump", [1e7, -1e7])
def test_a_jump_past_max_gap_is_an_error_that_names_skip_gaps(jump):
    from rig.errors import LogFormatError

    log = frames([100.0, 100.01, 100.01 + jump, 100.03 + jump])
    with pytest.raises(LogFormatError, match=r"^run\.log: frame 3: timestamp jumps .*--skip-gaps"):
        list(schedule([log], source="run.log"))
    # A jump within the bound is waited out.
    assert offsets(schedule([frames([0.0, 30.0])])) == [0.0, 30.0]
    assert offsets(schedule([frames([0.0, 90.0])], max_gap=100.0)) == [0.0, 90.0]


def test_skip_gaps_shortens_forward_jumps_and_reanchors_backward_ones():
    forward = frames([5.0, 5.01, 5.01 + 1e7, 5.02 + 1e7])
    assert offsets(schedule([forward], skip_gaps=0.5)) == pytest.approx([0.0, 0.01, 0.51, 0.52])
    backward = frames([1e7, 1e7 + 0.01, 5.0, 5.01, 5.02])
    expected = [0.0, 0.01, 0.01, 0.02, 0.03]
    assert offsets(schedule([backward], skip_gaps=0.5)) == pytest.approx(expected)


def test_timing_report_gives_no_drift_below_the_minimum_span():
    from rig.replay.timing import MIN_DRIFT_SPAN_S

    # The case: 0.025 s of replay with a few us of jitter read as -1,266,684 us/min.
    short = TimingReport.from_samples([0.0, 0.0125, 0.025], [2e-5, 1e-5, -1e-6])
    assert short.drift is None
    assert f"drift not measured (needs a span of {MIN_DRIFT_SPAN_S:g} s or more)" in short.summary()
    assert "us/min" not in short.summary()
    t = [i * 0.01 for i in range(int(MIN_DRIFT_SPAN_S / 0.01) + 1)]
    assert TimingReport.from_samples(t, [1e-6 * x for x in t]).drift == pytest.approx(1e-6)


def fd_log():
    log = frames([i * 0.001 for i in range(6)])
    log[2] = can.Message(
        arbitration_id=0x123, is_fd=True, data=bytes(range(12)), timestamp=log[2].timestamp
    )
    return log


def test_fd_frames_are_skipped_and_counted_on_a_classic_bus(virtual_pair):
    tx, rx = virtual_pair
    log = fd_log()
    report = Replayer(tx).play(schedule([log]))
    assert report.frames == 5 and report.skipped_fd == 1 and report.completed
    assert [bytes(m.data) for m in drain(rx)] == [
        bytes(m.data) for i, m in enumerate(log) if i != 2
    ]
    assert "skipped 1 CAN FD frames" in report.summary()


def test_fd_frames_are_sent_on_an_fd_bus():
    channel = f"replay-fd-{id(object())}"
    with (
        can.Bus(interface="virtual", channel=channel, protocol=can.CanProtocol.CAN_FD) as tx,
        can.Bus(interface="virtual", channel=channel) as rx,
    ):
        report = Replayer(tx).play(schedule([fd_log()]))
        assert report.frames == 6 and report.skipped_fd == 0
        assert [m.is_fd for m in drain(rx)] == [False, False, True, False, False, False]


def run_rig(*argv, timeout=60.0, status=None):
    """``python -m rig`` in a child process: a hang fails the test instead of stalling it.

    ``status``: the file its typed status reports go to (``rig.status``).
    """
    env = {**os.environ, STATUS_FILE_ENV: str(status)} if status else None
    return subprocess.run(
        [sys.executable, "-m", "rig", *map(str, argv)],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )


@pytest.fixture(scope="module")
def hub():
    from rig.bus.hub_process import HubProcess

    with HubProcess() as process:
        yield process


@pytest.mark.parametrize("bad", ["inf", "jump"])
def test_cli_bad_timestamp_after_frame_200_fails_in_one_line_instead_of_hanging(tmp_path, hub, bad):
    times = [i * 0.001 for i in range(300)]
    times[200] = float("inf") if bad == "inf" else times[199] + 1e7
    path = write_candump(tmp_path / "run.csv", frames(times))
    proc = run_rig("replay", path, "-i", "rig_hub", "-c", hub.channel, "--speed", "10")
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, proc.stderr
    assert err[-1].startswith(f"rig replay: error: {path}: frame 201: ")
    assert ("not finite" if bad == "inf" else "--skip-gaps") in err[-1]
    if bad == "jump":
        skipped = run_rig(
            "replay", path, "-i", "rig_hub", "-c", hub.channel, "--speed", "10", "--skip-gaps", "1"
        )
        assert skipped.returncode == 0, skipped.stderr
        assert "replayed 300 frames over" in skipped.stderr


def test_cli_fd_frame_on_the_classic_hub_is_skipped_and_counted_not_fatal(tmp_path, hub):
    log = frames([i * 0.001 for i in range(40)])
    log[20] = can.Message(arbitration_id=0x123, is_fd=True, data=bytes(16), timestamp=0.020)
    path = write_candump(tmp_path / "run.log", log)
    status = tmp_path / "replay.status"
    proc = run_rig(
        "replay", path, "-i", "rig_hub", "-c", hub.channel, "--speed", "10", status=status
    )
    assert proc.returncode == 0, proc.stderr
    result = last_event(status, "result")
    assert result is not None
    assert result.fields["frames"] == 39 and result.fields["skipped_fd"] == 1
    assert result.fields["drift"] is None
    assert "replayed 39 frames over" in proc.stderr
    assert "skipped 1 CAN FD frames (the bus is classic CAN" in proc.stderr
    assert "drift not measured" in proc.stderr


def test_cli_a_log_of_only_fd_frames_on_the_classic_hub_is_one_line_and_non_zero(tmp_path, hub):
    """It used to print "replayed 0 frames ... p50 0 us" and exit 0, as if it had worked."""
    log = [
        can.Message(arbitration_id=0x123, is_fd=True, data=bytes(16), timestamp=i * 0.001)
        for i in range(5)
    ]
    path = write_candump(tmp_path / "fd.log", log)
    proc = run_rig("replay", path, "-i", "rig_hub", "-c", hub.channel)
    assert proc.returncode != 0 and "Traceback" not in proc.stderr, proc.stderr
    assert "nothing replayed: every frame (5) is CAN FD" in proc.stderr.strip().splitlines()[-1]


def test_a_long_idle_gap_is_announced_not_silent(virtual_pair, monkeypatch, caplog):
    from rig.replay import player

    monkeypatch.setattr(player, "NOTICE_WAIT_S", 0.05)
    caplog.set_level("INFO", logger="rig.replay")
    tx, _ = virtual_pair
    report = Replayer(tx).play(schedule([frames([0.0, 0.001, 0.2])]))
    assert report.frames == 3
    assert "after 2 frames: an idle gap in the log (--skip-gaps S shortens it)" in caplog.text
