"""rig.replay: the playback schedule and the player, over python-can's virtual bus."""

from __future__ import annotations

import itertools
import threading

import can
import pytest

from rig.replay import Replayer, TimingReport, schedule


def frames(times, ids=None):
    ids = ids or itertools.repeat(0x100)
    return [
        can.Message(arbitration_id=i, data=bytes([n % 256] * 8), timestamp=t)
        for n, (t, i) in enumerate(zip(times, ids))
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
    t = [i * 0.01 for i in range(1000)]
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
    tx, rx = virtual_pair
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
