"""The engine of ``rig log``: record every frame of a bus to a log file.

Frames are received on a dedicated thread into a queue, so a slow disk never
stalls the socket, and written on the calling thread. The file is flushed at
least every ``flush_interval`` seconds in whole records (see
:mod:`rig.logio.writers`), so a SIGKILL loses at most that much. A write error
(disk full) cuts the file being written back to its own last good flush (or to
nothing), which is a valid log (for ``.blf``: whole log containers), with
:attr:`Recorder.frames` the frames all the files hold (a rotation closes a file
whole, and is a flush of the new one), and raises :class:`~rig.errors.LogFormatError`;
a lost bus ends the recording with
the queue drained and flushed, then re-raises the :class:`can.CanError`.

A stop records every frame that reached the bus before it, then ends, even
while frames keep coming (compared by timestamp: SocketCAN, python-can's
virtual bus and the loopback hub stamp frames on the epoch clock).

``.mf4`` is written by python-can only when closed, so it is recorded into a
candump journal ``<file>.mf4.journal.log`` (crash safe) and converted at close,
into a temporary renamed over ``<file>.mf4`` once complete; after a crash,
:func:`recover_journal` (``rig log --recover``) does that conversion.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path

import can

from rig.errors import LogFormatError
from rig.logio.readers import journal_path, read_frames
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
            self.journal = target = journal_path(self.path)
        self.writer = (
            RotatingLogWriter(target, max_bytes=file_size) if file_size else open_writer(target)
        )
        self._target = target
        self._good_size = 0
        self._good_frames = 0
        self._rotations = 0
        self._closed_frames = 0  # the frames of the rotated (closed, complete) files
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
        rotated: list[str] = getattr(self.writer, "rotated_files", [])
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
                    if len(rotated) != self._rotations:
                        self._rotated(self.frames - 1)
                        self.flush()  # the new file's header and first frame
                if time.monotonic() >= next_flush:
                    self.flush()
                    next_flush = time.monotonic() + interval
            self.flush()
        except OSError as exc:
            if len(rotated) != self._rotations:  # the new file could not be written
                self._rotated(self.frames)
            self._fail(exc)

    def _rotated(self, closed_frames: int) -> None:
        """The writer rotated: the closed file holds ``closed_frames`` in all (python-can
        closes it, flushing it whole, before renaming it); the new file holds nothing good
        until its first flush."""
        self._rotations = len(self.writer.rotated_files)  # type: ignore[attr-defined]
        self._closed_frames = self._good_frames = closed_frames
        self._good_size = 0

    def flush(self) -> None:
        flush_writer(self.writer)
        file = current_file(self.writer)
        if file is not None and not file.closed:
            self._good_size = os.fstat(file.fileno()).st_size
            self._good_frames = self.frames

    def _fail(self, exc: OSError) -> None:
        """Keep what reached the disk in whole records; drop the rest of the file.

        The writer's file still buffers records that did not fit: its descriptor is pointed
        at ``/dev/null`` first, so closing it (or the garbage collector) can never write them
        after the cut, where the space the cut freed would let them land.
        """
        self._closed = True
        file = current_file(self.writer)
        if file is not None and not file.closed:
            sink = os.open(os.devnull, os.O_WRONLY)
            try:
                os.dup2(sink, file.fileno())
            finally:
                os.close(sink)
        with contextlib.suppress(OSError, ValueError):
            self.writer.stop()  # into /dev/null: only closes the file
        current = self._target
        try:
            os.truncate(current, self._good_size)
        except FileNotFoundError:
            pass  # the rotation's new file was never created: nothing to cut
        except OSError as truncate_error:
            log.error("cannot truncate %s to its last good flush: %s", current, truncate_error)
        self.frames = self._good_frames
        kept = (
            f"it keeps the {self._good_frames - self._closed_frames} frames flushed before "
            f"({self._good_size} bytes), and the log {self.frames} frames in "
            f"{len(self.files)} files"
            if self._rotations
            else f"the log keeps the {self.frames} frames flushed before ({self._good_size} bytes)"
        )
        raise LogFormatError(f"writing {current} failed: {exc.strerror or exc}; {kept}") from None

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
        convert_journal(self.journal, self.path)


def convert_journal(journal: Path, path: Path) -> int:
    """Write the frames of the candump ``journal`` as the ``.mf4`` ``path``; returns their count.

    The ``.mf4`` is built in a temporary next to ``path`` and given the name ``path`` only
    once complete, never over an existing file (a hard link, where the filesystem has them);
    the journal is deleted only then. A torn last record of the journal (a SIGKILL or power
    cut while it was written) is dropped with a warning saying how many bytes, the frames
    before it kept. A failure leaves the journal and raises
    :class:`~rig.errors.LogFormatError` naming it.
    """
    partial = path.with_name(f".{path.stem}.partial{path.suffix}")
    count = 0
    try:
        with contextlib.suppress(FileNotFoundError):
            partial.unlink()  # left by a conversion that was interrupted: the journal is whole
        writer = open_writer(partial)
        try:
            for message in read_frames(journal, allow_torn_tail=True):
                writer.on_message_received(message)
                count += 1
        finally:
            writer.stop()
        _publish(partial, path)
    except (OSError, ValueError, LogFormatError) as exc:
        with contextlib.suppress(OSError):
            partial.unlink()
        raise LogFormatError(
            f"writing {path} failed: {exc}; the frames are kept in {journal}"
        ) from None
    journal.unlink()
    return count


def _publish(partial: Path, path: Path) -> None:
    """Give the complete ``partial`` the name ``path``, unless something already has it."""
    try:
        os.link(partial, path)
    except FileExistsError:
        raise LogFormatError(f"{path}: exists (created meanwhile); not overwritten") from None
    except OSError:  # no hard links here (FAT): a rename, after the check it cannot make atomic
        if path.exists():
            raise LogFormatError(f"{path}: exists (created meanwhile); not overwritten") from None
        os.replace(partial, path)
    else:
        partial.unlink()


def recover_journal(path: str | Path) -> int:
    """Build the ``.mf4`` ``path`` from the journal an interrupted recording left; returns the
    frame count. The journal is readable up to its last flush (whole records).

    Refuses (:class:`~rig.errors.LogFormatError`, one line) a path that is no ``.mf4``, has no
    journal, or already exists (nothing is overwritten).
    """
    path = Path(path)
    journal = journal_path(path)
    if path.suffix.lower() != ".mf4":
        raise LogFormatError(
            f"{path}: only .mf4 recordings keep a journal to recover; other formats are "
            "readable as they are after a crash (up to their last flush)"
        )
    if not journal.is_file():
        raise LogFormatError(f"{path}: no journal {journal} to recover from")
    if path.exists():
        raise LogFormatError(f"{path}: exists; move it away to build it from its journal {journal}")
    return convert_journal(journal, path)
