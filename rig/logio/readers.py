"""Read CAN log files into :class:`can.Message` objects (python-can's readers)."""

from __future__ import annotations

import contextlib
import gc
import io
import locale
import logging
import os
import re
import struct
import sys
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, TextIO

import can
from can.io import MESSAGE_READERS

from rig.errors import LogFormatError

log = logging.getLogger("rig.log")

READ_SUFFIXES = (".log", ".asc", ".blf", ".csv", ".mf4")

#: ``candump -l`` / python-can ``.log`` line: ``(1436509053.249713) vcan0 123#0011223344556677``.
_CANDUMP_LOG = re.compile(r"^\(\d+(\.\d+)?\)\s+\S+\s+[0-9A-Fa-f]+#")
#: Plain ``candump`` output, with or without ``-t a|z|d`` timestamps:
#: ``(1436509053.249713)  vcan0  123   [8]  00 11 22 33 44 55 66 77`` or
#: ``vcan0  1F334455   [2]  remote request``.
_CANDUMP_PLAIN = re.compile(
    r"^\s*(?:\((?P<ts>\d+(?:\.\d+)?)\)\s+)?(?P<channel>\S+)\s+(?P<id>[0-9A-Fa-f]{1,8})\s+"
    r"\[(?P<dlc>\d)\]\s*(?P<data>(?:[0-9A-Fa-f]{2}(?:\s+|$))*|remote request)\s*$"
)


def read_frames(path: str | Path, *, allow_torn_tail: bool = False) -> Iterator[can.Message]:
    """Iterate the frames of a ``.log`` (candump ``-l`` or plain candump), ``.asc``, ``.blf``,
    ``.csv`` or ``.mf4`` log.

    A missing, unreadable, truncated or unknown-suffix file raises
    :class:`~rig.errors.LogFormatError` naming the file (when opened, or while iterating).

    ``allow_torn_tail``: in a text log (``.log .asc .csv``) the bytes after the last end of
    line are a torn record (every writer ends a record with one): what a SIGKILL mid-write or
    a power cut (a NUL-filled tail) leaves. They are not read, and once the frames before
    them are all read a one-line warning (logger ``rig.log``) names the file, the bytes
    dropped and the frames kept. A file without a whole line, and any file without it, is
    read to its end.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in READ_SUFFIXES:
        raise LogFormatError(
            f"{path}: unknown log format {suffix or '(no suffix)'!r}; "
            f"expected one of {', '.join(READ_SUFFIXES)}"
        )
    if not path.is_file():
        journal = journal_path(path)
        if suffix == ".mf4" and journal.is_file():
            raise LogFormatError(
                f"{path}: no such log file, but {journal} holds the frames of an interrupted "
                f"recording: rig log --recover {path}"
            )
        raise LogFormatError(f"{path}: no such log file")
    size = _file_size(path)
    torn = _TornTail(path, size, size)
    if suffix in _TEXT_SUFFIXES:
        if allow_torn_tail:
            # A file without one whole line holds no record to keep: it is read as it is, so
            # a file that is no log at all gets the error that says so.
            torn.whole = _whole_lines_size(path, size) or size
        first = _first_line(path, torn.whole)
        if suffix == ".log" and first and not _CANDUMP_LOG.match(first):
            if not _CANDUMP_PLAIN.match(first):
                raise LogFormatError(
                    f"{path}: line 1 is neither candump -l nor candump output: {first[:60]!r}"
                )
            return torn.warned(_read_plain_candump(path, torn.whole))
        if suffix == ".asc" and first and not first.lower().startswith(("date", "base", "//")):
            raise LogFormatError(f"{path}: not a Vector ASC log (line 1: {first[:60]!r})")
        if suffix == ".csv" and first and not first.startswith("timestamp,arbitration_id"):
            raise LogFormatError(f"{path}: not a python-can CSV log (line 1: {first[:60]!r})")
    if suffix == ".blf":
        _check_blf_objects(path)
    failure = None
    with _quiet_asammdf_destructors():
        try:
            # ASC: absolute timestamps (from the header's date), like every other format.
            options = {"relative_timestamp": False} if suffix == ".asc" else {}
            if torn.dropped:  # the text readers take an open file too (python-can's stubs say not)
                text_reader: Any = MESSAGE_READERS[suffix]
                reader = text_reader(file=_head(path, torn.whole), **options)
            else:
                reader = can.LogReader(path, **options)
        except Exception as exc:  # each reader fails its own way (struct.error, BLFParseError ...)
            failure = _reason(exc)
        if failure is not None:
            gc.collect()  # the half-built reader goes now, while its destructor's noise is muted
    if failure is not None:
        raise LogFormatError(f"{path}: unreadable {suffix} log: {failure}")
    return torn.warned(_guarded(path, reader))


_TEXT_SUFFIXES = (".log", ".asc", ".csv")
_SCAN_CHUNK = 1 << 16


@dataclass
class _TornTail:
    """A text log of ``size`` bytes whose records end at byte ``whole``."""

    path: Path
    whole: int
    size: int

    @property
    def dropped(self) -> int:
        return self.size - self.whole

    def warned(self, frames: Iterator[can.Message]) -> Iterator[can.Message]:
        """``frames``, then the warning that the torn tail was dropped (if it was)."""
        if not self.dropped:
            return frames
        return self._warn_after(frames)

    def _warn_after(self, frames: Iterator[can.Message]) -> Iterator[can.Message]:
        count = 0
        for message in frames:
            count += 1
            yield message
        log.warning(
            "%s: its last %d bytes are a torn record (no end of line, as a SIGKILL or a power "
            "cut leaves): dropped; the %d frames before them are kept",
            self.path,
            self.dropped,
            count,
        )


def _file_size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError as exc:
        raise LogFormatError(f"{path}: cannot read: {exc.strerror}") from None


def _whole_lines_size(path: Path, size: int) -> int:
    """The size of ``path`` up to and with its last end of line (searched from the end)."""
    try:
        with path.open("rb") as file:
            end = size
            while end > 0:
                start = max(0, end - _SCAN_CHUNK)
                file.seek(start)
                newline = file.read(end - start).rfind(b"\n")
                if newline >= 0:
                    return start + newline + 1
                end = start
    except OSError as exc:
        raise LogFormatError(f"{path}: cannot read: {exc.strerror}") from None
    return 0


class _Head(io.RawIOBase):
    """The first ``limit`` bytes of a binary file, as a readable stream that closes it."""

    def __init__(self, file: io.FileIO | io.BufferedReader, limit: int) -> None:
        self._file, self._left = file, limit

    def readable(self) -> bool:
        return True

    def readinto(self, buffer: Any) -> int:
        view = memoryview(buffer)[: self._left]
        count = self._file.readinto(view) or 0
        self._left -= count
        return count

    def close(self) -> None:
        self._file.close()
        super().close()


def _head(path: Path, limit: int, encoding: str | None = None, errors: str | None = None) -> TextIO:
    """The first ``limit`` bytes of ``path`` as text (by default decoded as python-can decodes
    logs)."""
    try:
        raw = path.open("rb", buffering=0)
    except OSError as exc:
        raise LogFormatError(f"{path}: cannot read: {exc.strerror}") from None
    return io.TextIOWrapper(
        io.BufferedReader(_Head(raw, limit)),
        encoding=encoding or locale.getpreferredencoding(False),
        errors=errors,
    )


def journal_path(path: str | Path) -> Path:
    """The candump journal ``<file>.journal.log`` an ``.mf4`` recording writes until it closes."""
    path = Path(path)
    return path.with_name(path.name + ".journal.log")


@contextlib.contextmanager
def _quiet_asammdf_destructors() -> Iterator[None]:
    """asammdf's ``MDF4.__del__`` fails on an object its constructor gave up on (a truncated
    file) and Python prints that as "Exception ignored in ...": the file's error is already
    reported in one line, so that noise is dropped; any other unraisable goes to the usual hook."""
    previous = sys.unraisablehook

    def hook(unraisable: sys.UnraisableHookArgs) -> None:
        if not getattr(unraisable.object, "__module__", "").startswith("asammdf"):
            previous(unraisable)

    sys.unraisablehook = hook
    try:
        yield
    finally:
        sys.unraisablehook = previous


def _guarded(path: Path, reader: Iterable[can.Message]) -> Iterator[can.Message]:
    count = 0
    try:
        for message in reader:
            count += 1
            if (
                not message.is_remote_frame
                and not message.is_error_frame
                and len(message.data) != message.dlc
            ):
                # python-can's text readers take a line cut short for a frame with fewer bytes
                raise LogFormatError(
                    f"{path}: frame {count} (0x{message.arbitration_id:X}) has DLC "
                    f"{message.dlc} but {len(message.data)} data bytes: truncated or corrupt"
                )
            yield message
    except LogFormatError:
        raise
    except Exception as exc:  # a parser error anywhere means the file is corrupt or truncated
        raise LogFormatError(
            f"{path}: corrupt or truncated after {count} frames: {_reason(exc)}"
        ) from None
    finally:
        stop = getattr(reader, "stop", None)
        if stop is not None:
            stop()


def _read_plain_candump(path: Path, limit: int) -> Iterator[can.Message]:
    """The frames of the first ``limit`` bytes of the plain candump log ``path``."""
    with _head(path, limit, encoding="ascii", errors="replace") as file:
        for number, line in enumerate(file, start=1):
            if not line.strip():
                continue
            match = _CANDUMP_PLAIN.match(line)
            if match is None:
                raise LogFormatError(
                    f"{path}: line {number} is not candump output: {line.strip()[:60]!r}"
                )
            remote = match["data"] == "remote request"
            data = b"" if remote else bytes.fromhex(match["data"])
            dlc = int(match["dlc"])
            if not remote and len(data) != dlc:
                raise LogFormatError(
                    f"{path}: line {number}: [{dlc}] but {len(data)} data bytes (truncated?)"
                )
            yield can.Message(
                timestamp=float(match["ts"]) if match["ts"] else 0.0,
                arbitration_id=int(match["id"], 16),
                is_extended_id=len(match["id"]) > 3,
                is_remote_frame=remote,
                dlc=dlc,
                data=data,
                channel=match["channel"],
            )


_BLF_FILE_START = struct.Struct("<4sI")  # "LOGG", header size
#: "LOBJ", header size, header version, object size, object type
_BLF_OBJECT = struct.Struct("<4sHHII")
#: A log container's compression method and declared uncompressed size (after the header).
_BLF_CONTAINER = struct.Struct("<H6xL4x")
_BLF_LOG_CONTAINER, _BLF_ZLIB = 10, 2
#: Largest uncompressed BLF log container read (python-can and Vector write 128 KiB ones): a
#: container inflating beyond it is refused before anything holds its data.
MAX_BLF_CONTAINER_BYTES = 4 << 20
#: Largest ratio of a BLF file's inflated log containers, all together, to the file's size.
#: CAN traffic compresses 5x (the rig's frames, with counters and CRCs) to 11x (one constant
#: frame every 10 ms); a file of identical frames with one timestamp, whose every frame costs
#: the reader (and ``rig export``) memory, reaches 270x, and zlib allows 1000x.
MAX_BLF_EXPANSION = 64
#: A file inflating to at most this many bytes is never refused, whatever its ratio.
MIN_BLF_INFLATED_BOUND = 1 << 20
_INFLATE_CHUNK = 1 << 16


def blf_inflated_bound(size: int) -> int:
    """The most a BLF file of ``size`` bytes may inflate to, all its log containers together."""
    return max(MIN_BLF_INFLATED_BOUND, MAX_BLF_EXPANSION * size)


def _check_blf_objects(path: Path) -> None:
    """Walk the objects of a BLF file before python-can reads it.

    python-can's reader yields a truncated last container without complaint, and inflates
    each log container whole, so a cut file, a container that inflates (or says it
    inflates) beyond :data:`MAX_BLF_CONTAINER_BYTES`, and containers that inflate to more
    than :func:`blf_inflated_bound` of the file's size all together (many small bombs, each
    under the container bound: memory grows with the frames read), are caught here, in
    bounded memory, at the first container that crosses the bound.
    """
    try:
        with path.open("rb") as file:
            size = file.seek(0, 2)
            file.seek(0)
            start = file.read(_BLF_FILE_START.size)
            if len(start) < _BLF_FILE_START.size or _BLF_FILE_START.unpack(start)[0] != b"LOGG":
                raise LogFormatError(f"{path}: not a BLF file (no LOGG header)")
            position = _BLF_FILE_START.unpack(start)[1]
            budget = blf_inflated_bound(size)
            while position < size:
                file.seek(position)
                header = file.read(_BLF_OBJECT.size)
                if len(header) < _BLF_OBJECT.size:
                    raise LogFormatError(f"{path}: truncated BLF object header at byte {position}")
                signature, header_size, _, object_size, object_type = _BLF_OBJECT.unpack(header)
                if signature != b"LOBJ" or object_size < _BLF_OBJECT.size:
                    raise LogFormatError(f"{path}: corrupt BLF object at byte {position}")
                if position + object_size > size:
                    raise LogFormatError(
                        f"{path}: truncated: the BLF object at byte {position} needs "
                        f"{object_size} bytes, the file ends {size - position} bytes later"
                    )
                if object_type == _BLF_LOG_CONTAINER:
                    file.seek(position + header_size)
                    budget -= _check_container(
                        path, position, file, object_size - header_size, budget
                    )
                position += object_size + object_size % 4
    except OSError as exc:
        raise LogFormatError(f"{path}: cannot read: {exc.strerror}") from None


def _check_container(path: Path, position: int, file: BinaryIO, size: int, budget: int) -> int:
    """The bytes the log container at byte ``position`` inflates to; refused beyond
    :data:`MAX_BLF_CONTAINER_BYTES`, or beyond the ``budget`` the file's earlier containers
    left (:func:`blf_inflated_bound`)."""
    head = file.read(_BLF_CONTAINER.size)
    if len(head) < _BLF_CONTAINER.size:
        raise LogFormatError(f"{path}: corrupt BLF log container at byte {position}")
    method, declared = _BLF_CONTAINER.unpack(head)
    too_big = (
        f"{path}: the BLF log container at byte {position} inflates to more than "
        f"{MAX_BLF_CONTAINER_BYTES} bytes: refused (corrupt, or a decompression bomb)"
    )
    over_budget = (
        f"{path}: the BLF log containers up to byte {position} inflate to more than "
        f"{MAX_BLF_EXPANSION} times the file's size (at most "
        f"{blf_inflated_bound(os.fstat(file.fileno()).st_size)} "
        "bytes): refused (a decompression bomb, or corrupt)"
    )
    if declared > MAX_BLF_CONTAINER_BYTES:
        raise LogFormatError(too_big)
    if method != _BLF_ZLIB:
        if size - _BLF_CONTAINER.size > budget:
            raise LogFormatError(over_budget)
        return size - _BLF_CONTAINER.size
    inflater = zlib.decompressobj()
    remaining, inflated = size - _BLF_CONTAINER.size, 0
    try:
        while remaining > 0 and not inflater.eof:
            chunk = file.read(min(_INFLATE_CHUNK, remaining))
            if not chunk:
                break
            remaining -= len(chunk)
            while chunk and not inflater.eof:
                inflated += len(inflater.decompress(chunk, _INFLATE_CHUNK))
                if inflated > MAX_BLF_CONTAINER_BYTES:
                    raise LogFormatError(too_big)
                if inflated > budget:
                    raise LogFormatError(over_budget)
                chunk = inflater.unconsumed_tail
    except zlib.error as exc:
        raise LogFormatError(
            f"{path}: corrupt BLF log container at byte {position}: {exc}"
        ) from None
    return inflated


def _first_line(path: Path, limit: int) -> str:
    """The first line of ``path`` that is not blank, within its first ``limit`` bytes."""
    try:
        with path.open("rb") as whole, io.BufferedReader(_Head(whole, limit)) as file:
            for raw in file:
                line = raw.decode("ascii", errors="replace").strip()
                if line:
                    return line
    except OSError as exc:
        raise LogFormatError(f"{path}: cannot read: {exc.strerror}") from None
    return ""


def _reason(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__
