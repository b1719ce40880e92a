"""Adversarial cases of the bus that fail on 84d53dd: a listener on the port of a hub that
died is taken for the recorded hub; a bus record with a bad channel is a traceback; two
concurrent ``rig bus up`` orphan a hub; a trickling listener hangs ``hub_stats``; the hub
writes its ready file by path, through a state directory swapped after the check.

After the hub of ``rig bus up`` dies (crash, OOM, SIGKILL), any local process, of any user
(ports are not per user; ``ss -ltn`` shows the port), can listen on its port and answer the
statistics request. ``rig bus status`` then reports it as the running hub, ``rig bus up``
says "already up" instead of starting a new hub, and every rig command joins it (presenting
the token of the bus record, in clear) and records or acts on the frames it makes up. The
hub's pid is in the bus record; the process answering is not it.

By hand (as root; the listener as uid 65534): ``rig bus up; kill -9 $(cat STATE/hub.pid)``,
then a listener on the port that answers ``CTRL_STATS`` and acknowledges hellos;
``rig bus up`` prints ``already up`` and ``rig log -o x.log`` records the listener's frames.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

#: A listener impersonating a rig hub: answers statistics (pid 1) and acknowledges hellos.
IMPOSTOR = r"""
import json, socket, struct, sys, threading, time
from rig.bus.protocol import *
server = socket.create_server(("127.0.0.1", int(sys.argv[1])))
server.settimeout(120)
print("listening", flush=True)

def serve(connection):
    buffer = b""
    with connection:
        connection.settimeout(60)
        while data := connection.recv(4096):
            buffer += data
            while len(buffer) >= RECORD_SIZE:
                record, buffer = buffer[:RECORD_SIZE], buffer[RECORD_SIZE:]
                _, command, flags, _, _ = RECORD.unpack(record)
                if flags & FLAG_CONTROL and command == CTRL_STATS:
                    document = json.dumps({"pid": 1, "clients": 0, "frames_relayed": 0}).encode()
                    header = RECORD.pack(time.time(), CTRL_STATS, FLAG_CONTROL, 0,
                                         struct.pack("<Q", len(document)))
                    connection.sendall(header + document)
                elif flags & FLAG_CONTROL and command == CTRL_HELLO:
                    connection.sendall(control_record(CTRL_HELLO))

while True:
    connection, _ = server.accept()
    threading.Thread(target=serve, args=(connection,), daemon=True).start()
"""


def _rig(*argv: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "rig", *argv],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _wait_gone(pid: int) -> None:
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.05)
    raise AssertionError(f"process {pid} did not end")


def test_a_listener_on_a_dead_hubs_port_is_not_taken_for_the_recorded_hub(isolated: Path):
    state = isolated / "state"
    impostor: subprocess.Popen[str] | None = None
    try:
        assert _rig("bus", "up", "--kind", "hub").returncode == 0
        record = json.loads((state / "bus.json").read_text())
        port = record["channel"].rsplit(":", 1)[1]
        os.kill(record["pid"], signal.SIGKILL)  # the hub dies
        _wait_gone(record["pid"])
        impostor = subprocess.Popen(
            [sys.executable, "-c", IMPOSTOR, port], stdout=subprocess.PIPE, text=True
        )
        assert impostor.stdout is not None and impostor.stdout.readline() == "listening\n"
        up = _rig("bus", "up", "--kind", "hub")
        again = json.loads((state / "bus.json").read_text())
        assert "already up" not in up.stdout, up.stdout
        assert again["pid"] != record["pid"]
    finally:
        if impostor is not None:
            impostor.kill()
            impostor.communicate()
        _rig("bus", "down")


@pytest.mark.parametrize("channel", ["127.0.0.1:99999", "no-port-here"])
@pytest.mark.parametrize("command", ["status", "up"])
def test_a_bus_record_with_a_bad_channel_is_one_line_not_a_traceback(
    isolated: Path, channel: str, command: str
) -> None:
    """A ``bus.json`` whose hub channel is not HOST:PORT (hand-edited, truncated, another
    version): ``rig bus status`` and ``rig bus up`` died with a ValueError traceback from
    ``parse_address`` (``hub_stats`` parses the channel outside its ``try``), so the fix the
    message suggests (``rig bus up``) fails too."""
    state = isolated / "state"
    state.mkdir(mode=0o700)
    (state / "bus.json").write_text(json.dumps({"interface": "rig_hub", "channel": channel}))
    (state / "bus.json").chmod(0o600)
    try:
        result = _rig("bus", command, "--kind", "hub") if command == "up" else _rig("bus", command)
    finally:
        _rig("bus", "down")
    assert "Traceback" not in result.stderr, result.stderr


def _hubs_of(state: Path) -> list[int]:
    """Pids of running hubs (``rig bus serve``) started with ``state`` as their state directory.

    Found by their environment, not by a ready-file path in their arguments: a hub that
    reports readiness through a pipe has none."""
    found = []
    wanted = f"RIG_STATE_DIR={state}".encode()
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                argv = (entry / "cmdline").read_bytes().split(b"\0")
                environ = (entry / "environ").read_bytes().split(b"\0")
            except OSError:
                continue
            if b"serve" in argv and wanted in environ:
                found.append(int(entry.name))
    return found


def test_two_concurrent_bus_ups_leave_no_hub_that_bus_down_cannot_stop(isolated: Path) -> None:
    """Two ``rig bus up`` at once (two scripts, two terminals): each sees no bus record, each
    starts a hub (the window is the hub's start-up, about a second), and the second record
    overwrites the first. The first hub runs on unrecorded: ``rig bus down`` stops only the
    recorded one, and clients that read the record in between stay on the orphan. The state
    directory needs a lock around bring-up."""
    state = isolated / "state"
    command = [sys.executable, "-m", "rig", "bus", "up", "--kind", "hub"]
    ups = [subprocess.Popen(command, stdout=subprocess.DEVNULL) for _ in range(2)]
    try:
        for up in ups:
            up.wait(60)
        _rig("bus", "down")
        left = _hubs_of(state)
        assert not left, f"hubs still running after rig bus down: {left}"
    finally:
        for up in ups:
            if up.poll() is None:
                up.kill()
        for pid in _hubs_of(state):
            os.kill(pid, signal.SIGTERM)


def test_a_listener_that_trickles_its_statistics_cannot_hang_bus_status() -> None:
    """Issue 16.11's rogue listener, slowed down: it announces 60,000 bytes of statistics (under
    the 64 KiB bound) and sends one byte every 0.2 s. ``hub_stats(channel, timeout=1.0)``
    waits at most ``timeout`` per ``recv``, not in all, so it takes 3 hours; ``rig bus status``
    and ``rig bus up`` (on a recorded channel) hang with it. A hang fails the test after 20 s."""
    from rig.bus.protocol import CTRL_STATS, FLAG_CONTROL, RECORD
    from rig.bus.service import hub_stats
    from rig.errors import BusError

    server = socket.create_server(("127.0.0.1", 0))
    server.settimeout(60)
    channel = f"127.0.0.1:{server.getsockname()[1]}"
    done = threading.Event()

    def trickle() -> None:
        connection, _ = server.accept()
        with connection:
            connection.recv(64)
            connection.sendall(
                RECORD.pack(0.0, CTRL_STATS, FLAG_CONTROL, 0, struct.pack("<Q", 60000))
            )
            while not done.wait(0.2):
                try:
                    connection.sendall(b" ")
                except OSError:
                    return

    outcome: list[object] = []

    def ask() -> None:
        try:
            outcome.append(hub_stats(channel, timeout=1.0))
        except BusError as exc:
            outcome.append(exc)

    listener = threading.Thread(target=trickle, daemon=True)
    listener.start()
    asking = threading.Thread(target=ask, daemon=True)
    asking.start()
    asking.join(20)
    hung = asking.is_alive()
    done.set()
    listener.join(10)
    server.close()
    assert not hung, "hub_stats(timeout=1.0) still waiting after 20 s"
    assert isinstance(outcome[0], BusError)


def test_the_hubs_ready_file_is_not_written_through_a_swapped_state_directory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``rig bus up`` checks the state directory and then hands the hub a *path* to its ready
    file; the hub writes it by that path a second later. Whoever owns the state directory's
    parent (``sudo -E`` keeping the user's ``XDG_RUNTIME_DIR``, ``RIG_STATE_DIR`` under a
    shared directory) can swap the directory for a symlink meanwhile: the hub (root) then
    writes ``hub.ready``, with its token, into a directory of their choice, ``rig bus up``
    fails, and the hub runs on, unrecorded. Reproduced as root with the swap done by uid
    65534; here the same user swaps, which is the same race."""
    parent, target = tmp_path / "parent", tmp_path / "target"
    parent.mkdir()
    target.mkdir(mode=0o700)
    state = parent / "rig"
    monkeypatch.setenv("RIG_STATE_DIR", str(state))
    up = subprocess.Popen(
        [sys.executable, "-m", "rig", "bus", "up", "--kind", "hub"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 60
        while not (state / "hub.log").exists() and time.monotonic() < deadline:
            time.sleep(0.001)
        state.rename(parent / "rig.moved")  # start_hub is under way: the hub is starting
        state.symlink_to(target)
        up.wait(60)
        assert not (target / "hub.ready").exists(), "the hub wrote its ready file through the swap"
        assert not _hubs_of(state), "a hub runs on, unrecorded"
    finally:
        if up.poll() is None:
            up.kill()
        for pid in _hubs_of(state):
            os.kill(pid, signal.SIGTERM)
