"""The engine of ``rig log``: record every frame of a bus to a log file.

Frames are received on a dedicated thread into a queue, so a slow disk never
stalls the socket, and written on the calling thread. The file is flushed at
least every ``flush_interval`` seconds in whole records (see
:mod:`rig.logio.writers`), so a SIGKILL loses at most that much. A write error
truncates the file back to its last good flush and raises
:class:`~rig.errors.LogFormatError`; a lost bus ends the recording with the
queue drained and flushed, then re-raises the :class:`can.CanError`.

A stop records every frame that reached the bus before it, then ends, even
while frames keep coming (compared by timestamp: SocketCAN, python-can's
virtual bus and the loopback hub stamp frames on the epoch clock).

``.mf4`` is written by python-can only when closed, so it is recorded into a
candump journal ``<file>.mf4.journal.log`` (crash safe) and converted at close.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path

import can

from rig.errors import LogFormatError
from rig.logio.readers import read_frames
from rig.logio.writers import RotatingLogWriter, current_file, flush_writer, open_writer

log = logging.getLogger("rig.log")

_END = object()


class Recorder:
    """Write the frames of one bus session to ``path``."""

    def __init__(
        self,
        path: str | Path,
        *,
        file_size: int = 0,
        flush_interval: float = 0.5,
        frame_hook: Callable[[can.Message], None] | None = None,
    ) -> None:
        self.path = Path(path)
        self.flush_interval = flush_interval
        self.frame_hook = frame_hook
        self.frames = 0
        self.journal: Path | None = None
        target = self.path
        if self.path.suffix.lower() == ".mf4":
            if file_size:
                raise LogFormatError(f"{self.path}: --file-size rotation is not available for .mf4")
            self.journal = target = self.path.with_name(self.path.name + ".journal.log")
        self.writer = (
            RotatingLogWriter(target, max_bytes=file_size) if file_size else open_writer(target)
        )
        self._target = target
        self._good_size = 0
        self._queue: queue.SimpleQueue[object] = queue.SimpleQueue()
        self._bus_error: can.CanError | None = None
        self._closed = False

    @property
    def files(self) -> list[str]:
        """Every file written, oldest first (rotated files, then the current one)."""
        rotated = getattr(self.writer, "rotated_files", [])
        return [*rotated, str(self.path)]

    def record(self, bus: can.BusABC, stop: threading.Event) -> None:
        """Record until ``stop`` is set (returns) or the bus is lost (raises :class:`can.CanError`).

        Every frame received before either is written and flushed.
        """
        receiver = threading.Thread(
            target=self._receive, args=(bus, stop), name="rig-log-receive", daemon=True
        )
        receiver.start()
        try:
            self._write_until_end()
        finally:
            stop.set()
            receiver.join()
        if self._bus_error is not None:
            raise self._bus_error

    def _receive(self, bus: can.BusABC, stop: threading.Event) -> None:
        put = self._queue.put
        try:
            while not stop.is_set():
                message = bus.recv(0.1)
                if message is not None:
                    put(message)
            # What reached the bus before the stop belongs to the log, however far behind we are;
            # what comes later does not, or a bus busier than we can record would never let us stop.
            stopped_at = time.time()
            while (message := bus.recv(0)) is not None and message.timestamp <= stopped_at:
                put(message)
        except can.CanError as exc:
            self._bus_error = exc
        finally:
            put(_END)

    def _write_until_end(self) -> None:
        get = self._queue.get
        write = self.writer.on_message_received
        hook = self.frame_hook
        interval = self.flush_interval
        next_flush = time.monotonic() + interval
        try:
            while True:
                try:
                    message = get(timeout=interval)
                except queue.Empty:
                    message = None
                if message is _END:
                    break
                if message is not None:
                    write(message)  # type: ignore[arg-type]
                    self.frames += 1
                    if hook is not None:
                        hook(message)  # type: ignore[arg-type]
                if time.monotonic() >= next_flush:
                    self.flush()
                    next_flush = time.monotonic() + interval
            self.flush()
        except OSError as exc:
            self._fail(exc)

    def flush(self) -> None:
        flush_writer(self.writer)
        file = current_file(self.writer)
        if file is not None and not file.closed:
            self._good_size = os.fstat(file.fileno()).st_size

    def _fail(self, exc: OSError) -> None:
        """Keep what reached the disk in whole records; drop the rest of the file."""
        self._closed = True
        try:
            self.writer.stop()
        except OSError:
            pass  # the failing flush again; the file is truncated below
        current = self._target
        try:
            os.truncate(current, self._good_size)
        except OSError as truncate_error:
            log.error("cannot truncate %s to its last good flush: %s", current, truncate_error)
        raise LogFormatError(
            f"writing {current} failed: {exc.strerror or exc}; the log keeps the frames flushed before "
            f"({self._good_size} bytes)"
        ) from None

    def close(self) -> None:
        """Flush and close the log (and build the ``.mf4`` from its journal)."""
        if self._closed:
            return
        self._closed = True
        try:
            self.writer.stop()
        except OSError as exc:
            raise LogFormatError(f"closing {self._target} failed: {exc.strerror or exc}") from None
        if self.journal is not None:
            self._convert_journal()

    def _convert_journal(self) -> None:
        assert self.journal is not None
        try:
            writer = open_writer(self.path)
            for message in read_frames(self.journal):
                writer.on_message_received(message)
            writer.stop()
        except (OSError, ValueError) as exc:
            raise LogFormatError(
                f"writing {self.path} failed: {exc}; the frames are kept in {self.journal}"
            ) from None
        self.journal.unlink()
