"""The loopback hub across processes: relay order, no loss, no echo, lost connections, loopback
only, bounded and validated traffic."""

from __future__ import annotations

import itertools
import json
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from rig.bus import HubBus, describe_bus
from rig.bus.hub_process import HubProcess
from rig.bus.protocol import CTRL_HELLO, RECORD, RECORD_SIZE, control_record
from rig.bus.service import hub_stats

pytestmark = pytest.mark.slow

RECEIVER = r"""
import json, sys, can
bus = can.Bus(interface="rig_hub", channel=sys.argv[1])
print("connected", flush=True)
expected = int(sys.argv[2])
seqs = []
while len(seqs) < expected:
    msg = bus.recv(20.0)
    if msg is None:
        break
    seqs.append(int.from_bytes(msg.data[:4], "little"))
bus.shutdown()
print(json.dumps({"count": len(seqs), "in_order": seqs == list(range(expected))}))
"""

SENDER = r"""
import sys, can
bus = can.Bus(interface="rig_hub", channel=sys.argv[1])
for seq in range(int(sys.argv[2])):
    data = seq.to_bytes(4, "little") + b"\xAA" * 4
    bus.send(can.Message(arbitration_id=0x7FF & seq, is_extended_id=False, data=data))
bus.shutdown()
"""


@pytest.fixture
def hub() -> Iterator[HubProcess]:
    with HubProcess() as process:
        yield process


def wait_for(condition, what: str, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def frame(seq: int) -> can.Message:
    return can.Message(arbitration_id=0x123, is_extended_id=False, data=seq.to_bytes(4, "little"))


def test_frames_relayed_in_order_without_loss_to_other_processes(hub: HubProcess) -> None:
    count = 20_000
    receivers = [
        subprocess.Popen(
            [sys.executable, "-c", RECEIVER, hub.channel, str(count)],
            stdout=subprocess.PIPE,
            text=True,
        )
        for _ in range(3)
    ]
    try:
        for receiver in receivers:
            assert receiver.stdout.readline().strip() == "connected"
        subprocess.run(
            [sys.executable, "-c", SENDER, hub.channel, str(count)], check=True, timeout=60
        )
        results = [
            json.loads(receiver.communicate(timeout=60)[0].splitlines()[-1])
            for receiver in receivers
        ]
    finally:
        for receiver in receivers:
            receiver.kill()
            receiver.wait()
    assert results == [{"count": count, "in_order": True}] * 3
    stats = hub_stats(hub.channel)
    assert stats["frames_relayed"] == count and stats["slow_client_disconnects"] == 0


def test_no_echo_to_the_sender_unless_receive_own_messages(hub: HubProcess) -> None:
    with (
        HubBus(hub.channel) as a,
        HubBus(hub.channel) as b,
        HubBus(hub.channel, receive_own_messages=True) as c,
    ):
        a.send(frame(1))
        assert b.recv(5).data[:1] == b"\x01"
        b.send(frame(2))
        # An echo of frame 1 would reach a before frame 2 (the hub relays in arrival order).
        assert a.recv(5).data[:1] == b"\x02"
        seen = [c.recv(5), c.recv(5)]
        assert [m.data[0] for m in seen] == [1, 2] and all(m.is_rx for m in seen)
        c.send(frame(3))
        own = c.recv(5)
        assert own.data[0] == 3 and not own.is_rx
        assert b.recv(5).data[0] == 3 and a.recv(5).data[0] == 3
        assert describe_bus(a) == f"loopback hub {hub.channel}"


def test_a_client_receives_every_frame_sent_once_it_is_constructed(hub: HubProcess) -> None:
    # HubBus returns only after the hub acknowledged its hello: no frame sent later can miss it
    with HubBus(hub.channel) as sender:
        for seq in range(50):
            with HubBus(hub.channel) as late:
                assert hub_stats(hub.channel)["clients"] == 2
                sender.send(frame(seq))
                received = late.recv(5)
                assert received is not None and received.data[0] == seq


def test_a_hub_that_does_not_acknowledge_is_an_initialization_error() -> None:
    silent = socket.create_server(("127.0.0.1", 0))  # the kernel accepts; nobody ever answers
    closing = socket.create_server(("127.0.0.1", 0))

    def read_hello_and_close() -> None:
        connection = closing.accept()[0]
        connection.recv(RECORD_SIZE)
        connection.close()

    closer = threading.Thread(target=read_hello_and_close, daemon=True)
    closer.start()
    try:
        with pytest.raises(
            can.CanInitializationError, match=r"did not acknowledge joining within 0.2 s"
        ):
            HubBus(f"127.0.0.1:{silent.getsockname()[1]}", connect_timeout=0.2)
        with pytest.raises(
            can.CanInitializationError, match="closed the connection before acknowledging"
        ):
            HubBus(f"127.0.0.1:{closing.getsockname()[1]}", connect_timeout=5)
    finally:
        closer.join(5)
        silent.close()
        closing.close()


def test_hub_timestamps_are_strictly_increasing(hub: HubProcess) -> None:
    with HubBus(hub.channel) as a, HubBus(hub.channel) as b:
        for seq in range(500):
            a.send(frame(seq))
        stamps = [b.recv(5).timestamp for _ in range(500)]
    assert all(later > earlier for earlier, later in itertools.pairwise(stamps))
    assert abs(stamps[-1] - time.time()) < 60


def test_hub_killed_clients_get_errors_on_recv_and_send(hub: HubProcess) -> None:
    receiver, sender = HubBus(hub.channel), HubBus(hub.channel)
    try:
        sender.send(frame(7))
        wait_for(lambda: hub_stats(hub.channel)["frames_relayed"] == 1, "the frame relayed")
        hub.kill()
        # The frame relayed before the hub died is delivered first, then the loss is reported.
        assert receiver.recv(5).data[0] == 7
        with pytest.raises(can.CanOperationError, match="closed the connection"):
            receiver.recv(5)
        with pytest.raises(can.CanOperationError, match=r"closed the connection|lost"):
            sender.send(frame(8))
    finally:
        receiver.shutdown()
        sender.shutdown()


def test_slow_client_is_disconnected_not_starved() -> None:
    with HubProcess(max_queue_frames=1000) as hub:
        slow = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        slow.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        slow.connect((hub.host, hub.port))
        slow.sendall(control_record(CTRL_HELLO, b"\x00"))  # ... and never reads
        try:
            wait_for(lambda: hub_stats(hub.channel)["clients"] == 1, "the slow client")
            with HubBus(hub.channel) as sender:
                for seq in range(300_000):
                    sender.send(frame(seq))
                    if seq % 10_000 == 0 and hub_stats(hub.channel)["slow_client_disconnects"]:
                        break
            wait_for(
                lambda: hub_stats(hub.channel)["slow_client_disconnects"] == 1,
                "the slow client dropped",
            )
            assert "cannot keep up" in hub.log_text()
            slow.settimeout(10)
            with pytest.raises(ConnectionResetError):
                while slow.recv(65536):
                    pass
        finally:
            slow.close()


def test_python_can_logger_records_from_the_hub(hub: HubProcess, tmp_path: Path) -> None:
    out = tmp_path / "canlogger.log"
    logger = subprocess.Popen(
        [sys.executable, "-m", "can.logger", "-i", "rig_hub", "-c", hub.channel, "-f", str(out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        wait_for(out.exists, "can.logger to open its file", timeout=60)
        with HubBus(hub.channel) as sender:
            for seq in range(100):
                sender.send(frame(seq))
        wait_for(lambda: hub_stats(hub.channel)["frames_relayed"] == 100, "the frames")
        time.sleep(1.0)  # can.logger drops what it has not received when interrupted
    finally:
        logger.send_signal(2)
        logger.wait(20)
    lines = out.read_text().splitlines()
    assert len(lines) == 100 and lines[0].endswith("123#00000000 R")


def test_hub_listens_on_loopback_only(hub: HubProcess) -> None:
    listening = []
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        address, port = local.split(":")
        if state == "0A" and int(port, 16) == hub.port:
            listening.append(socket.inet_ntoa(bytes.fromhex(address)[::-1]))
    assert listening == ["127.0.0.1"]
    refused = subprocess.run(
        [sys.executable, "-m", "rig", "bus", "serve", "--host", "0.0.0.0"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert refused.returncode == 2 and "loopback only" in refused.stderr


def test_closing_a_client_with_unread_frames_loses_none_of_what_it_sent(hub):
    """Closing a socket with unread incoming data resets the connection, which would discard the
    frames sent last that the hub had not read yet: HubBus.shutdown drains to the hub's EOF
    first."""
    rx = HubBus(channel=hub.channel)
    try:
        received = 0
        for _ in range(5):
            tx, other = HubBus(channel=hub.channel), HubBus(channel=hub.channel)
            for _ in range(50):  # frames tx never reads
                other.send(can.Message(arbitration_id=0x300, data=bytes(8), is_extended_id=False))
            time.sleep(0.05)
            for i in range(10):
                tx.send(
                    can.Message(arbitration_id=0x123, data=bytes([i]) * 8, is_extended_id=False)
                )
            tx.shutdown()
            other.shutdown()
            while (msg := rx.recv(0.5)) is not None:
                received += msg.arbitration_id == 0x123
        assert received == 50
    finally:
        rx.shutdown()


def test_a_connection_without_hello_is_dropped_and_counted() -> None:
    with HubProcess(hello_timeout=0.5) as hub:
        idle = socket.create_connection((hub.host, hub.port))
        idle.settimeout(30)
        try:
            with pytest.raises(ConnectionResetError):
                while idle.recv(65536):
                    pass
        finally:
            idle.close()
        assert hub_stats(hub.channel)["hello_timeouts"] == 1


def test_a_standard_id_beyond_11_bits_is_not_relayed(hub: HubProcess) -> None:
    # A raw client: HubBus itself refuses to send such a frame (tests/test_bus_defects.py).
    with HubBus(hub.channel) as receiver, socket.create_connection(("127.0.0.1", hub.port)) as raw:
        raw.sendall(
            control_record(CTRL_HELLO, b"\x00")
            + RECORD.pack(0.0, 0xFFFFFFFF, 0, 0, bytes(8))
            + RECORD.pack(0.0, 0x123, 0, 8, bytes([5]) + bytes(7))
        )
        received = receiver.recv(5)
        assert received.arbitration_id == 0x123 and received.data[0] == 5
    stats = hub_stats(hub.channel)
    assert stats["rejected_records"]["id"] == 1 and stats["frames_relayed"] == 1
