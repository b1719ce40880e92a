"""The hub's relay in-process, with fake transports, a fake event loop and fake clocks.

What the hub bounds and checks: record validation, joining (hello timeout, token),
unread replies, each client's rate and burst, and timestamps across wall-clock steps.
"""

from __future__ import annotations

import asyncio
import itertools
import time
from collections.abc import Callable

import pytest

from rig.bus.hub import MAX_UNJOINED_REPLY_BYTES, Hub, _Client
from rig.bus.protocol import (
    CLIENT_PROVES,
    CTRL_HELLO,
    CTRL_NONCE,
    CTRL_REFUSED,
    CTRL_STATS,
    FLAG_CONTROL,
    FLAG_ERROR,
    FLAG_EXTENDED,
    FLAG_OWN,
    FLAG_REMOTE,
    RECORD,
    RECORD_SIZE,
    control_record,
    proof,
    proof_records,
)


class FakeTransport(asyncio.Transport):
    """Keeps what is written (a client that never reads: nothing leaves the queue)."""

    def __init__(self, number: int) -> None:
        super().__init__()
        self.sent = bytearray()
        self.paused = False
        self.closed = False
        self.number = number

    def write(self, data: bytes | bytearray | memoryview) -> None:
        self.sent += data

    def get_write_buffer_size(self) -> int:
        return len(self.sent)

    def is_closing(self) -> bool:
        return self.closed

    def pause_reading(self) -> None:
        self.paused = True

    def resume_reading(self) -> None:
        self.paused = False

    def close(self) -> None:
        self.closed = True

    def abort(self) -> None:
        self.closed = True

    def get_extra_info(self, name: str, default: object = None) -> object:
        return ("127.0.0.1", 40000 + self.number) if name == "peername" else default

    def records(self) -> list[tuple]:
        whole = len(self.sent) - len(self.sent) % RECORD_SIZE
        return list(RECORD.iter_unpack(bytes(self.sent[:whole])))

    def frames(self) -> list[tuple]:
        return [r for r in self.records() if not r[2] & FLAG_CONTROL]


class Handle:
    def __init__(self) -> None:
        self._cancelled = False

    def cancel(self) -> None:
        self._cancelled = True

    def cancelled(self) -> bool:
        return self._cancelled


class FakeLoop:
    """Runs callbacks only when told: ``run_soon()`` the ready ones, ``fire_timers()`` the rest."""

    def __init__(self) -> None:
        self.soon: list[Callable[[], None]] = []
        self.timers: list[tuple[float, Callable[[], None], Handle]] = []

    def call_soon(self, callback: Callable[[], None]) -> None:
        self.soon.append(callback)

    def call_later(self, delay: float, callback: Callable[[], None]) -> Handle:
        handle = Handle()
        self.timers.append((delay, callback, handle))
        return handle

    def run_soon(self) -> None:
        ready, self.soon = self.soon, []
        for callback in ready:
            callback()

    def fire_timers(self) -> None:
        timers, self.timers = self.timers, []
        for _, callback, handle in timers:
            if not handle.cancelled():
                callback()


class Clock:
    def __init__(self, now: float = 1000.0) -> None:
        self.now = now

    def __call__(self) -> float:
        return self.now


def frame(seq: int, arbitration_id: int = 0x123, flags: int = 0, dlc: int = 8) -> bytes:
    return RECORD.pack(0.0, arbitration_id, flags, dlc, seq.to_bytes(4, "little") + bytes(4))


def answer(client: _Client, transport: FakeTransport, token: bytes) -> bytes:
    """What a client holding ``token`` sends before its hello: nothing without a token, else
    its challenge (sent here) and then its proof (returned)."""
    if not token:
        return b""
    client_nonce = b"12345678"
    client.data_received(control_record(CTRL_NONCE, client_nonce))
    hub_nonce = next(r[4] for r in transport.records() if r[1] == CTRL_NONCE)
    return proof_records(proof(token, CLIENT_PROVES, client_nonce, hub_nonce))


class Bench:
    """A hub on a fake loop and a fake monotonic clock, and its clients."""

    def __init__(self, **options: object) -> None:
        self.loop = FakeLoop()
        self.clock = Clock()
        self.hub = Hub(clock=self.clock, loop=self.loop, **options)  # type: ignore[arg-type]
        self.count = 0

    def connect(self, hello: bool = True, token: bytes = b"") -> tuple[_Client, FakeTransport]:
        self.count += 1
        client, transport = _Client(self.hub), FakeTransport(self.count)
        client.connection_made(transport)
        if hello:
            client.data_received(
                answer(client, transport, token) + control_record(CTRL_HELLO, b"\x00")
            )
            assert client.joined
            transport.sent.clear()
            self.clock.now += 1.0  # the hello's share of the client's rate is back
        return client, transport


def test_invalid_records_are_dropped_and_counted_by_reason() -> None:
    bench = Bench()
    sender, _ = bench.connect()
    _, receiver = bench.connect()
    valid = [
        frame(1, 0x7FF),
        frame(2, 0x1FFFFFFF, FLAG_EXTENDED),
        frame(3, 0x7FF, FLAG_REMOTE, dlc=8),
        frame(4, 0x20000000 - 1, FLAG_ERROR),
        frame(5, 0, dlc=0),
    ]
    invalid = {
        "id": [frame(10, 0xFFFFFFFF), frame(11, 0x800), frame(12, 0x20000000, FLAG_EXTENDED)],
        "flags": [frame(13, 0x100, 0x40), frame(14, 0x100, FLAG_OWN), frame(15, 0x100, 0x10)],
        "dlc": [frame(16, 0x100, dlc=9), frame(17, 0x100, dlc=255)],
        "control": [RECORD.pack(0.0, 99, FLAG_CONTROL, 0, bytes(8))],
    }
    mixed = [valid[0], *invalid["id"], valid[1], *invalid["flags"], valid[2]]
    mixed += [*invalid["dlc"], valid[3], *invalid["control"], valid[4]]
    sender.data_received(b"".join(mixed))
    assert [r[1] for r in receiver.frames()] == [0x7FF, 0x1FFFFFFF, 0x7FF, 0x1FFFFFFF, 0]
    assert [int.from_bytes(r[4][:4], "little") for r in receiver.frames()] == [1, 2, 3, 4, 5]
    stats = bench.hub.stats()
    assert stats["rejected_records"] == {
        "id": 3,
        "flags": 3,
        "dlc": 2,
        "control": 1,
        "not_joined": 0,
    }
    assert stats["malformed_records"] == 9 and stats["frames_relayed"] == 5


def test_frames_before_the_hello_are_dropped_and_the_ones_after_relayed() -> None:
    bench = Bench()
    _, receiver = bench.connect()
    late, _ = bench.connect(hello=False)
    late.data_received(frame(1) + frame(2) + control_record(CTRL_HELLO, b"\x00") + frame(3))
    assert [int.from_bytes(r[4][:4], "little") for r in receiver.frames()] == [3]
    assert bench.hub.stats()["rejected_records"]["not_joined"] == 2


def test_a_connection_that_never_joins_is_dropped_after_the_hello_timeout() -> None:
    bench = Bench(hello_timeout=5.0)
    _, silent_transport = bench.connect(hello=False)
    _, joined_transport = bench.connect()
    assert [delay for delay, _, _ in bench.loop.timers] == [5.0, 5.0]
    bench.loop.fire_timers()
    assert silent_transport.closed and not joined_transport.closed
    assert bench.hub.stats()["hello_timeouts"] == 1


def test_a_connection_that_never_reads_its_replies_is_dropped() -> None:
    # 10,000 statistics requests, never read: without a bound the replies would pile up.
    bench = Bench(max_rate=1e12, burst=100_000)
    flooder, transport = bench.connect(hello=False)
    flooder.data_received(control_record(CTRL_STATS) * 10_000)
    assert transport.closed
    assert len(transport.sent) <= MAX_UNJOINED_REPLY_BYTES + 1024
    assert bench.hub.stats()["request_floods"] == 1


def test_requests_are_taken_at_the_client_rate_too() -> None:
    bench = Bench(max_rate=1000.0, burst=10)
    asker, transport = bench.connect(hello=False)
    asker.data_received(control_record(CTRL_STATS) * 50)
    assert transport.sent.count(b'"pid"') == 10 and transport.paused  # one document per reply


def test_a_hub_with_a_token_admits_only_clients_presenting_it() -> None:
    token = bytes(range(16))
    bench = Bench(token=token)
    intruder, intruder_transport = bench.connect(hello=False)
    intruder.data_received(
        answer(intruder, intruder_transport, bytes(16)) + control_record(CTRL_HELLO, b"\x00")
    )
    assert not intruder.joined and intruder_transport.closed
    assert intruder_transport.records()[-1][1:3] == (CTRL_REFUSED, FLAG_CONTROL)
    bare, bare_transport = bench.connect(hello=False)
    bare.data_received(control_record(CTRL_HELLO, b"\x00") + frame(1))
    assert not bare.joined and bare_transport.closed
    member, member_transport = bench.connect(token=token)
    assert member.joined and not member_transport.closed
    assert bench.hub.stats()["auth_failures"] == 2 and bench.hub.clients == [member]


def test_one_flooding_client_does_not_hold_back_the_others() -> None:
    """The mechanism of fairness: a client's backlog is taken a burst at a time, and
    another client's frame is relayed after at most one burst, not after the backlog."""
    bench = Bench(burst=64, max_rate=1e9)
    flooder, flooder_transport = bench.connect()
    legit, _ = bench.connect()
    _, receiver = bench.connect()
    flooder.data_received(b"".join(frame(seq, 0x100) for seq in range(10_000)))
    assert flooder_transport.paused  # its socket pushes back while its backlog waits
    legit.data_received(frame(0, 0x200))
    while bench.loop.soon or bench.loop.timers:
        bench.clock.now += 1.0
        bench.loop.run_soon()
        bench.loop.fire_timers()
    ids = [r[1] for r in receiver.frames()]
    assert len(ids) == 10_001 and ids.index(0x200) == 64
    assert not flooder_transport.paused


def test_each_client_is_taken_at_most_at_its_rate() -> None:
    bench = Bench(burst=100, max_rate=10_000.0)
    flooder, flooder_transport = bench.connect()
    _, receiver = bench.connect()
    flooder.data_received(b"".join(frame(seq) for seq in range(1000)))
    assert len(receiver.frames()) == 100 and flooder_transport.paused
    assert bench.loop.timers and not bench.loop.soon  # waits for its tokens, not at once
    bench.clock.now += 0.00501  # 50 more records' worth
    bench.loop.fire_timers()
    assert len(receiver.frames()) == 150
    assert bench.hub.stats()["throttled"] == 2


def test_timestamps_follow_the_monotonic_clock_across_a_wall_clock_step(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    wall = Clock(1.7e9)
    monkeypatch.setattr(time, "time", wall)  # whoever reads the wall clock sees the step
    bench = Bench()
    bench.hub = Hub(clock=bench.clock, wall_clock=wall, loop=bench.loop)  # type: ignore[arg-type]
    sender, _ = bench.connect()
    _, receiver = bench.connect()
    for seq in range(20):
        if seq == 10:
            wall.now -= 10.0  # the wall clock steps back 10 s (NTP, an operator)
        sender.data_received(frame(seq))
        bench.clock.now += 0.01
        wall.now += 0.01
    stamps = [r[0] for r in receiver.frames()]
    assert stamps[0] == pytest.approx(1.7e9)
    assert [round(b - a, 6) for a, b in itertools.pairwise(stamps)] == [0.01] * 19


def test_records_sent_before_a_close_are_still_relayed() -> None:
    bench = Bench(burst=10, max_rate=1e9)
    sender, _ = bench.connect()
    _, receiver = bench.connect()
    sender.data_received(b"".join(frame(seq) for seq in range(100)) + b"\x00" * 5)
    sender.connection_lost(None)
    assert len(receiver.frames()) == 100
    assert bench.hub.stats()["partial_records"] == 1 and bench.hub.clients != []
