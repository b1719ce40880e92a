"""Defects of the second adversarial review on the client side of the bus and on the hub's
bounds: a client never hands its token to an unproven listener; frames the hub would drop
are refused at ``send``; every failure to open ``rig_hub`` is python-can's initialization
error; idle connections cannot keep clients out of the hub nor flood its log."""

from __future__ import annotations

import json
import logging
import resource
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from rig.bus import HubBus
from rig.bus.hub import LOOP_ERRORS_PER_MINUTE, Hub, _LoopErrorLog
from rig.bus.hub_process import HubProcess
from rig.bus.protocol import (
    CTRL_HELLO,
    CTRL_NONCE,
    RECORD,
    RECORD_SIZE,
    control_record,
    proof_records,
)
from rig.errors import BusError
from rig.replay import Replayer


@pytest.fixture
def hub() -> Iterator[HubProcess]:
    with HubProcess() as process:
        yield process


def test_a_client_does_not_send_its_token_to_a_listener_that_cannot_prove_it_holds_it() -> None:
    """A listener on a dead hub's port answers the challenge with made-up bytes and
    acknowledges every hello: the client refuses to join and has sent nothing derived
    from the token but its challenge."""
    token = bytes(range(16))
    server = socket.create_server(("127.0.0.1", 0))
    received = bytearray()

    def impostor() -> None:
        connection, _ = server.accept()
        with connection:
            connection.settimeout(10)
            # It answers the challenge with a made-up proof and acknowledges a hello at once.
            received.extend(connection.recv(RECORD_SIZE))
            connection.sendall(
                control_record(CTRL_NONCE, bytes(8))
                + proof_records(bytes(32))
                + control_record(CTRL_HELLO)
            )
            while data := connection.recv(4096):  # whatever the client sends next, until it leaves
                received.extend(data)

    thread = threading.Thread(target=impostor, daemon=True)
    thread.start()
    channel = f"127.0.0.1:{server.getsockname()[1]}"
    with pytest.raises(can.CanInitializationError, match="does not prove it holds our token"):
        HubBus(channel, token=token.hex(), connect_timeout=10)
    thread.join(10)
    server.close()
    records = list(RECORD.iter_unpack(bytes(received)))
    assert [record[1] for record in records] == [CTRL_NONCE]  # no proof, no hello
    assert token[:8] not in received and token[8:] not in received


@pytest.mark.parametrize(
    ("arbitration_id", "extended"), [(0xFFFFFFFF, False), (0x800, False), (0x20000000, True)]
)
def test_a_frame_the_hub_would_drop_is_refused_at_send(
    hub: HubProcess, arbitration_id: int, extended: bool
) -> None:
    message = can.Message(arbitration_id=arbitration_id, is_extended_id=extended, check=False)
    with HubBus(hub.channel) as bus, pytest.raises(can.CanOperationError, match="beyond"):
        bus.send(message)


def test_replaying_an_id_the_hub_would_drop_fails_instead_of_counting_it_replayed(
    hub: HubProcess,
) -> None:
    bad = can.Message(arbitration_id=0xFFFFFFFF, is_extended_id=False, check=False)
    with HubBus(hub.channel) as bus, pytest.raises(BusError, match="after 0 replayed frames"):
        Replayer(bus).play([(0.0, bad)])


def test_rig_hub_with_an_unsafe_state_directory_is_a_python_can_initialization_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    state = tmp_path / "state"
    state.mkdir(mode=0o755)
    state.chmod(0o755)
    monkeypatch.setenv("RIG_STATE_DIR", str(state))
    with pytest.raises(can.CanInitializationError, match="mode 0755"):
        can.Bus(interface="rig_hub")


def test_event_loop_errors_are_counted_but_logged_at_a_bounded_rate(
    caplog: pytest.LogCaptureFixture,
) -> None:
    hub = Hub(clock=lambda: 100.0)
    handler = _LoopErrorLog(hub)
    with caplog.at_level(logging.ERROR, logger="rig.bus.hub"):
        for _ in range(1000):
            handler(
                None,
                {
                    "message": "socket.accept() out of system resource",
                    "exception": OSError(24, "Too many open files"),
                },
            )  # type: ignore[arg-type]
    assert hub.stats()["loop_errors"] == 1000
    assert len(caplog.records) == LOOP_ERRORS_PER_MINUTE
    assert all("\n" not in record.getMessage() for record in caplog.records)


def _limit_descriptors() -> None:
    resource.setrlimit(resource.RLIMIT_NOFILE, (100, 100))


def test_idle_connections_do_not_keep_a_client_out_of_a_hub_short_of_descriptors(
    tmp_path: Path,
) -> None:
    """120 idle connections to a hub allowed 100 descriptors, with a 60 s hello timeout: they
    used to exhaust its descriptors, so a client could join only when they timed out, and
    every failed accept logged a traceback. Unjoined connections are capped below the limit,
    the oldest dropped first, so the client joins (well before the 60 s)."""
    ready, log_path = tmp_path / "ready", tmp_path / "hub.log"
    command = [sys.executable, "-m", "rig", "bus", "serve", "--ready-file", str(ready)]
    command += ["--hello-timeout", "60"]
    with log_path.open("wb") as log_file:
        process = subprocess.Popen(
            command, stdout=log_file, stderr=log_file, preexec_fn=_limit_descriptors
        )
    idle: list[socket.socket] = []
    try:
        while not ready.exists():
            assert process.poll() is None, log_path.read_text()
            threading.Event().wait(0.02)
        info = json.loads(ready.read_text())
        address = (info["host"], info["port"])
        idle = [socket.create_connection(address) for _ in range(120)]
        with HubBus(f"{info['host']}:{info['port']}", connect_timeout=30) as bus:
            assert bus.channel_info.startswith("loopback hub")
    finally:
        for connection in idle:
            connection.close()
        process.terminate()
        process.wait(30)
    text = log_path.read_text()
    assert "Traceback" not in text and "out of system resource" not in text
    assert '"unjoined_evictions": ' in text and '"unjoined_evictions": 0,' not in text
