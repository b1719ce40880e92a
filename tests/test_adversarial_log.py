"""Adversarial cases of ``rig log`` that the second wave's fixes miss (each fails on 84d53dd).

- a full disk after a ``--file-size`` rotation: the current file is "cut" to the size of
  the *previous* file's last flush, which extends it with NUL bytes (unreadable), and the
  frame count reported is not the frames the files hold;
- an existing log created between the existence check and the bus opening (another
  ``rig log`` to the same name, a slow hub): it is truncated without ``--force``;
- ``rig log --recover`` of a journal with a torn tail recovers nothing.
"""

from __future__ import annotations

import errno
import os
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from rig.bus.protocol import CTRL_HELLO, RECORD_SIZE, control_record
from rig.errors import LogFormatError
from rig.logio import read_frames
from rig.logio import recorder as recorder_module
from rig.logio.recorder import Recorder


def _frames(n: int) -> list[can.Message]:
    return [
        can.Message(
            arbitration_id=0x100 + k % 16,
            is_extended_id=False,
            data=k.to_bytes(4, "little") + bytes(4),
        )
        for k in range(n)
    ]


def test_a_full_disk_after_a_rotation_keeps_the_current_file_a_valid_log(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``rig log -o r.log --file-size N`` on a disk that fills up after a rotation: every file
    left must be a readable log, and the recorder's frame count must be what they hold."""
    path = tmp_path / "r.log"
    real_flush = recorder_module.flush_writer
    state = {"armed": False, "written": 0}

    def flush_or_disk_full(writer):
        if state["armed"]:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_flush(writer)

    monkeypatch.setattr(recorder_module, "flush_writer", flush_or_disk_full)
    recorder: Recorder

    def hook(message: can.Message) -> None:
        state["written"] += 1
        if state["written"] == 10:
            recorder.flush()  # a good flush of the first file (a few hundred bytes)
        if state["written"] == 60:  # the first file has rotated by now (1000-byte files)
            assert len(recorder.files) > 1, "the test expects a rotation by frame 60"
            state["armed"] = True  # the disk is full from here on

    recorder = Recorder(path, file_size=1000, flush_interval=1.0, frame_hook=hook)
    channel = f"adversarial-{os.getpid()}"
    with (
        can.Bus(interface="virtual", channel=channel) as rx,
        can.Bus(interface="virtual", channel=channel) as tx,
    ):
        for message in _frames(70):
            tx.send(message)
        stop = threading.Event()
        stop.set()  # record what is already on the bus, then end
        with pytest.raises(LogFormatError, match="No space left on device"):
            recorder.record(rx, stop)

    current = path.read_bytes()
    nul = current.count(0)
    assert nul == 0, f"{path} was cut to the previous file's flush size: {nul} NUL bytes"

    held = sum(len(list(read_frames(name))) for name in recorder.files)
    assert recorder.frames == held


RIG_LOG = (sys.executable, "-m", "rig", "log")


class _SlowHub:
    """A hub on loopback that acknowledges the first client's hello only when told to."""

    def __init__(self) -> None:
        self.server = socket.create_server(("127.0.0.1", 0))
        self.server.settimeout(60)
        self.channel = f"127.0.0.1:{self.server.getsockname()[1]}"
        self.hello_received = threading.Event()
        self.acknowledge = threading.Event()
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        connection, _ = self.server.accept()
        with connection:
            connection.settimeout(60)
            received = b""
            while len(received) < RECORD_SIZE:
                received += connection.recv(RECORD_SIZE)
            self.hello_received.set()
            self.acknowledge.wait(60)
            connection.sendall(control_record(CTRL_HELLO))
            self.done.wait(60)

    def close(self) -> None:
        self.acknowledge.set()
        self.done.set()
        self.thread.join(10)
        self.server.close()


@pytest.fixture
def slow_hub() -> Iterator[_SlowHub]:
    hub = _SlowHub()
    yield hub
    hub.close()


def test_a_log_created_while_the_bus_opens_is_not_truncated_without_force(
    isolated: Path, slow_hub: _SlowHub
) -> None:
    """``rig log -o x.asc`` checks that x.asc does not exist, then opens the bus; a file that
    appears meanwhile (a second ``rig log`` to the same name, a copy) must not be truncated:
    without ``--force`` an existing log is never overwritten."""
    path = isolated / "x.asc"
    process = subprocess.Popen(
        [*RIG_LOG, "-o", str(path), "-i", "rig_hub", "-c", slow_hub.channel],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert slow_hub.hello_received.wait(90), "rig log never connected"
        precious = b"".join(b"%d\n" % k for k in range(20000))
        path.write_bytes(precious)  # written by someone else while the bus opens
        slow_hub.acknowledge.set()
        if _wait_ready(process):
            process.send_signal(signal.SIGTERM)
        process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert path.read_bytes() == precious


def _wait_ready(process: subprocess.Popen[str]) -> bool:
    """Read stderr until ``rig log: ready`` (True) or the process ends (False)."""
    assert process.stderr is not None
    return any(line.startswith("rig log: ready") for line in process.stderr)


@pytest.mark.parametrize("tail", [b"(1797433276.99", b"\0" * 4096], ids=["torn line", "NUL tail"])
def test_recover_keeps_the_frames_before_a_torn_journal_tail(tmp_path: Path, tail: bytes) -> None:
    """A journal whose end was torn (a power cut mid-write, or the NUL-filled tail a
    filesystem leaves after one): ``rig log --recover x.mf4`` refuses the whole journal
    ("corrupt or truncated after 100 frames") and recovers nothing, although the 100 frames
    before the tail are intact; a recovery is for exactly this case."""
    path = tmp_path / "x.mf4"
    journal = recorder_module.journal_path(path)
    lines = b"".join(
        b"(%d.%06d) vcan0 123#%016X\n" % (1000 + k // 100, k % 100, k) for k in range(100)
    )
    journal.write_bytes(lines + tail)
    assert recorder_module.recover_journal(path) == 100
    assert len(list(read_frames(path))) == 100
