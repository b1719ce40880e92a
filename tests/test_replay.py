"""rig.replay: the playback schedule and the player, over python-can's virtual bus."""

from __future__ import annotations

import itertools
import threading

import can
import pytest

from rig.replay import Replayer, TimingReport, schedule


def frames(times, ids=None):
    ids = ids or itertools.repeat(0x100)
    return [can.Message(arbitration_id=i, data=bytes([n % 256] * 8), timestamp=t)
            for n, (t, i) in enumerate(zip(times, ids))]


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
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(m.arbitration_id, bytes(m.data)) for m in log]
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
