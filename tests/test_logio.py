"""rig.logio: every format round-trips, plain candump logs read, bad files fail with one
LogFormatError."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import can
import pytest

from rig.errors import LogFormatError
from rig.logio import (
    Recorder,
    RotatingLogWriter,
    flush_writer,
    open_writer,
    read_frames,
    read_sidecar,
    write_sidecar,
)

FORMATS = (".log", ".asc", ".blf", ".csv", ".mf4")


def frames(count: int = 50) -> list[can.Message]:
    return [
        can.Message(
            timestamp=1_700_000_000.0 + 0.001 * k,
            arbitration_id=0x100 + k % 8,
            is_extended_id=False,
            data=bytes([k % 256, 1, 2, 3, 4, 5, 6, 7]),
        )
        for k in range(count)
    ]


def write(path: Path, messages: list[can.Message]) -> None:
    writer = open_writer(path)
    for message in messages:
        writer.on_message_received(message)
    writer.stop()


@pytest.mark.parametrize("suffix", FORMATS)
def test_round_trip(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"run{suffix}"
    sent = frames()
    write(path, sent)
    got = list(read_frames(path))
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
        (m.arbitration_id, bytes(m.data)) for m in sent
    ]
    assert got[-1].timestamp == pytest.approx(sent[-1].timestamp, abs=1e-3)


@pytest.mark.parametrize("suffix", (".log", ".asc", ".blf", ".csv"))
def test_flushed_file_is_readable_while_the_writer_is_open(tmp_path: Path, suffix: str) -> None:
    """What a SIGKILL leaves behind: everything up to the last flush, in whole records."""
    path = tmp_path / f"open{suffix}"
    writer = open_writer(path)
    for message in frames(300):
        writer.on_message_received(message)
    flush_writer(writer)
    for message in frames(7):  # written after the flush, not yet on disk
        writer.on_message_received(message)
    assert len(list(read_frames(path))) == 300
    writer.stop()


def test_rotation_keeps_every_frame(tmp_path: Path) -> None:
    path = tmp_path / "rot.log"
    writer = RotatingLogWriter(path, max_bytes=2000)
    sent = frames(400)
    for message in sent:
        writer.on_message_received(message)
    writer.stop()
    assert len(writer.rotated_files) > 3
    got = [m for name in [*writer.rotated_files, str(path)] for m in read_frames(name)]
    assert [m.data[0] for m in got] == [m.data[0] for m in sent]


def test_rotation_refuses_mf4(tmp_path: Path) -> None:
    with pytest.raises(LogFormatError, match="rotation"):
        RotatingLogWriter(tmp_path / "x.mf4", max_bytes=1000)


def test_plain_candump_logs(tmp_path: Path) -> None:
    path = tmp_path / "candump.log"
    path.write_text(
        " (1436509052.249713)  vcan0  123   [8]  11 22 33 44 55 66 77 88\n"
        " (1436509052.449847)  vcan0  1F334455   [2]  AA BB\n"
        " (1436509052.650004)  vcan0  200   [4]  remote request\n"
        "\n"
    )
    got = list(read_frames(path))
    assert [(m.arbitration_id, m.is_extended_id, m.dlc, bytes(m.data)) for m in got] == [
        (0x123, False, 8, bytes.fromhex("1122334455667788")),
        (0x1F334455, True, 2, b"\xaa\xbb"),
        (0x200, False, 4, b""),
    ]
    assert got[2].is_remote_frame and got[0].timestamp == pytest.approx(1436509052.249713)
    untimed = tmp_path / "untimed.log"
    untimed.write_text("  vcan0  123   [2]  01 02\n")
    assert bytes(next(read_frames(untimed)).data) == b"\x01\x02"


def test_candump_l_format_with_direction(tmp_path: Path) -> None:
    path = tmp_path / "dash_l.log"
    path.write_text("(1436509052.249713) vcan0 123#1122 R\n(1436509052.249800) can1 12345678#R T\n")
    got = list(read_frames(path))
    assert got[0].is_rx and bytes(got[0].data) == b"\x11\x22"
    assert got[1].is_extended_id and got[1].is_remote_frame and not got[1].is_rx


def error_of(path: Path) -> str:
    with pytest.raises(LogFormatError) as info:
        list(read_frames(path))
    message = str(info.value)
    assert str(path) in message and "\n" not in message
    return message


def test_unknown_suffix_and_missing_file(tmp_path: Path) -> None:
    assert "unknown log format '.trc'" in error_of(tmp_path / "x.trc")
    assert "no such log file" in error_of(tmp_path / "missing.log")


@pytest.mark.parametrize(
    ("name", "content"),
    [
        ("garbage.log", b"this is not a log\n"),
        ("cut.log", b"(1436509052.249713) vcan0 123#1122\n(1436509052.3) vcan0 12"),
        ("cut_plain.log", b" (1.0)  vcan0  123   [8]  11 22 33\n"),
        ("garbage.blf", b"\x00" * 200),
        ("garbage.asc", b"hello\nworld\n"),
        ("garbage.csv", b"a,b,c\n1,2,3\n"),
        ("garbage.mf4", b"MDF     garbage" * 10),
        ("binary.log", bytes(range(256))),
    ],
)
def test_bad_files_fail_with_one_line(tmp_path: Path, name: str, content: bytes) -> None:
    path = tmp_path / name
    path.write_bytes(content)
    error_of(path)


def test_truncated_blf(tmp_path: Path) -> None:
    path = tmp_path / "whole.blf"
    write(path, frames(3000))
    data = path.read_bytes()
    cut = tmp_path / "cut.blf"
    cut.write_bytes(data[: len(data) - 100])
    error_of(cut)


def test_sidecar_round_trip(tmp_path: Path) -> None:
    log = tmp_path / "run.log"
    assert read_sidecar(log) == {}
    path = write_sidecar(log, {"bus": "loopback hub 127.0.0.1:1", "frames_recorded": 3})
    assert path == tmp_path / "run.log.json"
    assert read_sidecar(log) == {"bus": "loopback hub 127.0.0.1:1", "frames_recorded": 3}
    path.write_text("{broken")
    with pytest.raises(LogFormatError, match=r"run\.log\.json"):
        read_sidecar(log)


def test_open_writer_errors(tmp_path: Path) -> None:
    with pytest.raises(LogFormatError, match=r"cannot write '\.txt'"):
        open_writer(tmp_path / "x.txt")
    with pytest.raises(LogFormatError, match="cannot create"):
        open_writer(tmp_path / "no" / "dir.log")


@pytest.mark.parametrize("suffix", FORMATS)
def test_open_writer_never_truncates_an_existing_file(tmp_path: Path, suffix: str) -> None:
    """The file is created exclusively (``O_EXCL``): one that exists, however recently it was
    made, is refused in one line and left as it was."""
    path = tmp_path / f"taken{suffix}"
    precious = b"".join(b"%d\n" % k for k in range(1000))
    path.write_bytes(precious)
    with pytest.raises(LogFormatError) as refused:
        open_writer(path)
    assert (
        str(refused.value)
        == f"{path}: exists (created by someone else meanwhile?); not overwritten"
    )
    assert path.read_bytes() == precious


def test_an_exclusive_sidecar_never_replaces_one_and_leaves_no_temporary(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import errno
    import os

    log = tmp_path / "run.log"
    write_sidecar(log, {"frames_recorded": 1})
    with pytest.raises(FileExistsError):
        write_sidecar(log, {"frames_recorded": 2}, exclusive=True)
    assert read_sidecar(log) == {"frames_recorded": 1}
    write_sidecar(log, {"frames_recorded": 3})  # not exclusive (--recover): replaced
    assert read_sidecar(log) == {"frames_recorded": 3}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.log.json"]

    def full_disk(*args: object) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "replace", full_disk)  # the last step of the write fails
    with pytest.raises(OSError, match="No space left on device"):
        write_sidecar(tmp_path / "other.log", {"frames_recorded": 4})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.log.json"]


class EndlessBus(can.BusABC):
    """A bus busier than any recorder: a frame, stamped now, on every receive."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.sent = 0
        super().__init__(channel="endless")

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.sent >= self.limit:
            raise can.CanOperationError(
                f"still receiving after {self.limit} frames: the stop was ignored"
            )
        self.sent += 1
        return can.Message(
            timestamp=time.time(),
            arbitration_id=0x123,
            is_extended_id=False,
            data=self.sent.to_bytes(4, "little"),
        ), False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        raise NotImplementedError


def test_a_stop_ends_the_recording_while_frames_keep_coming(tmp_path: Path) -> None:
    path = tmp_path / "busy.log"
    recorder = Recorder(path)
    stop = threading.Event()
    with EndlessBus(limit=2_000_000) as bus:
        stopper = threading.Timer(0.3, stop.set)
        stopper.start()
        recorder.record(bus, stop)
        stopper.join()
    recorder.close()
    recorded = list(read_frames(path))
    assert 0 < len(recorded) == recorder.frames
    assert [int.from_bytes(m.data[:4], "little") for m in recorded] == list(
        range(1, len(recorded) + 1)
    )


def _blf_bomb(path: Path, inflated: int, declared: int) -> None:
    """A BLF file whose one log container inflates to ``inflated`` zero bytes (``declared`` in
    its header), compressed in pieces so the test itself never holds it."""
    import struct
    import zlib

    deflater = zlib.compressobj(9)
    piece = bytes(1 << 20)
    body = b"".join(deflater.compress(piece) for _ in range(inflated >> 20)) + deflater.flush()
    valid = path.with_name("valid.blf")
    with can.Logger(str(valid)) as writer:
        writer.on_message_received(frames(1)[0])
    header = valid.read_bytes()[:144]  # python-can's BLF file header
    container = struct.pack("<H6xL4x", 2, declared) + body
    obj = struct.pack("<4sHHII", b"LOBJ", 16, 1, 16 + len(container), 10) + container
    path.write_bytes(header + obj + bytes(len(obj) % 4))


def test_a_blf_decompression_bomb_is_refused_before_it_is_inflated(tmp_path: Path) -> None:
    import tracemalloc

    from rig.logio.readers import MAX_BLF_CONTAINER_BYTES

    for declared in (128 * 1024, 1 << 30):  # lying about its size, or saying it
        path = tmp_path / f"bomb{declared}.blf"
        _blf_bomb(path, 256 << 20, declared)
        assert path.stat().st_size < 1 << 20
        tracemalloc.start()
        try:
            with pytest.raises(
                LogFormatError,
                match=rf"bomb{declared}\.blf: the BLF log container at byte 144 inflates to more "
                rf"than {MAX_BLF_CONTAINER_BYTES} bytes: refused",
            ):
                list(read_frames(path))
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert peak < 4 * MAX_BLF_CONTAINER_BYTES


def test_a_big_valid_blf_still_reads(tmp_path: Path) -> None:
    path = tmp_path / "big.blf"
    sent = frames(20_000)
    with can.Logger(str(path)) as writer:
        for msg in sent:
            writer.on_message_received(msg)
    assert [m.data for m in read_frames(path)] == [m.data for m in sent]


def test_many_small_blf_containers_inflating_beyond_the_file_bound_are_refused_early(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A .blf of identical frames (one timestamp) compresses 270x, every container under
    the 4 MiB bound: the total is bounded against the file's size, refused in one line naming
    the file, at the first container that crosses the bound, before the rest is inflated."""
    from rig.logio import readers

    path = tmp_path / "many.blf"
    same = can.Message(arbitration_id=0x123, data=bytes(8), timestamp=1.0, is_extended_id=False)
    with can.Logger(str(path)) as writer:
        for _ in range(60_000):  # 60,000 x 48-byte objects: 22 containers of 128 KiB
            writer.on_message_received(same)
    size = path.stat().st_size
    assert readers.blf_inflated_bound(size) < 48 * 60_000
    checked: list[int] = []
    real_check = readers._check_container

    def counting_check(*args: Any) -> int:
        checked.append(args[1])
        return real_check(*args)

    monkeypatch.setattr(readers, "_check_container", counting_check)
    with pytest.raises(LogFormatError) as refused:
        list(read_frames(path))
    message = str(refused.value)
    assert "\n" not in message and message.startswith(f"{path}: the BLF log containers up to ")
    assert f"more than {readers.MAX_BLF_EXPANSION} times the file's size" in message
    assert f"byte {checked[-1]} " in message
    stopped_after = len(checked)

    checked.clear()  # the same walk without the file bound reaches every container
    monkeypatch.setattr(readers, "MIN_BLF_INFLATED_BOUND", 1 << 40)
    assert sum(1 for _ in read_frames(path)) == 60_000
    assert stopped_after < len(checked)


def test_a_blf_of_rig_traffic_is_far_inside_the_file_bound(tmp_path: Path) -> None:
    """The bound leaves the rig's own recordings readable: a quiet bus (one constant frame every
    10 ms, the most compressible traffic the rig records) inflates 11x."""
    from rig.logio import readers

    path = tmp_path / "quiet.blf"
    with can.Logger(str(path)) as writer:
        for k in range(40_000):
            writer.on_message_received(
                can.Message(
                    arbitration_id=0x123,
                    data=bytes(8),
                    timestamp=1 + 0.01 * k,
                    is_extended_id=False,
                )
            )
    assert readers.MAX_BLF_EXPANSION * path.stat().st_size / 4 > 48 * 40_000
    assert sum(1 for _ in read_frames(path)) == 40_000
