"""Open python-can log writers that reach the disk only in whole records.

Each writer gets a file with a large buffer, so the file grows only when
:func:`flush_writer` is called (between frames): a process killed at any
moment leaves a log that is readable up to its last flush.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import can
from can.io import MESSAGE_WRITERS, BaseRotatingLogger
from can.io.generic import MessageWriter, SizedMessageWriter

from rig.errors import LogFormatError

WRITE_SUFFIXES = (".log", ".asc", ".blf", ".csv", ".mf4")
ROTATING_SUFFIXES = (".log", ".asc", ".blf", ".csv")
_TEXT_SUFFIXES = (".log", ".asc", ".csv")

#: Larger than several seconds of a saturated 1 Mbit/s bus in any format.
BUFFER_BYTES = 16 * 1024 * 1024


def open_writer(path: str | Path, **kwargs: Any) -> MessageWriter:
    """python-can's writer for the suffix of ``path`` (``.log .asc .blf .csv .mf4``), on a file
    this call creates: an existing ``path`` (even one created a moment ago by another process)
    is refused with :class:`~rig.errors.LogFormatError`, never truncated (``O_EXCL``).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in WRITE_SUFFIXES:
        raise LogFormatError(
            f"{path}: cannot write {suffix or '(no suffix)'!r} logs; "
            f"use one of {', '.join(WRITE_SUFFIXES)}"
        )
    writer_class = MESSAGE_WRITERS[suffix]
    try:
        if suffix == ".mf4":
            # asammdf opens the file by name: it is created here first, exclusively, so the
            # name is ours when asammdf writes to it.
            os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            return writer_class(path, **kwargs)
        if suffix in _TEXT_SUFFIXES:
            file: Any = path.open("x", buffering=BUFFER_BYTES, encoding="ascii")
        else:
            file = path.open("xb", buffering=BUFFER_BYTES)
    except FileExistsError:
        raise LogFormatError(
            f"{path}: exists (created by someone else meanwhile?); not overwritten"
        ) from None
    except OSError as exc:
        raise LogFormatError(f"{path}: cannot create: {exc.strerror}") from None
    return writer_class(file, **kwargs)


def flush_writer(writer: MessageWriter) -> None:
    """Push every frame written so far to the file (whole records only)."""
    if isinstance(writer, BaseRotatingLogger):
        writer = writer.writer
    if isinstance(writer, can.BLFWriter):
        # python-can's BLF writer has no public flush: close the open log container.
        writer._flush()
    file = getattr(writer, "file", None)
    if file is not None and not file.closed:
        file.flush()


def current_file(writer: MessageWriter) -> Any:
    """The open file object of ``writer`` (the current one for a rotating logger)."""
    if isinstance(writer, BaseRotatingLogger):
        writer = writer.writer
    return getattr(writer, "file", None)


class RotatingLogWriter(can.SizedRotatingLogger):
    """:class:`can.SizedRotatingLogger` whose files are opened by :func:`open_writer`.

    ``rotated_files`` lists the closed files in order (the current file keeps
    the base name).
    """

    def __init__(self, base_filename: str | Path, max_bytes: int, **kwargs: Any) -> None:
        suffix = Path(base_filename).suffix.lower()
        if suffix not in ROTATING_SUFFIXES:
            raise LogFormatError(
                f"{base_filename}: --file-size rotation supports "
                f"{', '.join(ROTATING_SUFFIXES)} only"
            )
        self.rotated_files: list[str] = []
        super().__init__(base_filename=base_filename, max_bytes=max_bytes, **kwargs)
        self.namer = self._remember

    def _remember(self, name: str | os.PathLike[str]) -> str:
        self.rotated_files.append(str(name))
        return str(name)

    def _get_new_writer(self, filename: str | os.PathLike[str]) -> SizedMessageWriter:
        writer = open_writer(os.fspath(filename), **self.writer_kwargs)
        assert isinstance(writer, SizedMessageWriter)
        return writer
