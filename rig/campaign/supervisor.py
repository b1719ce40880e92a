"""Child-process supervision: start, wait for a typed ready report, stop a whole process group.

Every child runs in its own session (its own process group), so a Ctrl-C on the
terminal reaches only the supervisor, which then stops the children in order:
the stop signal first, then ``SIGKILL`` for the group after a grace period.
Use :class:`Supervisor` as a context manager so that happens on any exit path.
If the supervisor itself is killed (``SIGKILL``, no exit path at all), Linux
sends each rig child ``SIGTERM``: the child asks for it at start-up
(:func:`die_with_supervisor`, ``prctl(PR_SET_PDEATHSIG)``), so it stops cleanly
and keeps what it recorded.

Readiness and results are typed reports (:mod:`rig.status`): each child gets
its own status file in the supervisor's private directory through
``RIG_STATUS_FILE``. Nothing is parsed out of a child's output; its last lines
serve only as the reason in a one-line error.
"""

from __future__ import annotations

import collections
import contextlib
import ctypes
import logging
import os
import queue
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from types import FrameType
from typing import IO, Any

from rig.errors import ExperimentError
from rig.status import READY, RESULT, STATUS_FILE_ENV, StatusEvent, read_events

log = logging.getLogger(__name__)

#: Lines of each child's output kept for error messages.
TAIL_LINES = 40
#: Each child's environment names its supervisor's pid, so the child can follow it.
SUPERVISOR_PID_ENV = "RIG_SUPERVISOR_PID"
#: How often a waiting supervisor looks for a child's ``ready`` report (s).
READY_POLL_S = 0.05
#: ``prctl`` option: the signal the kernel sends when the parent dies (linux/prctl.h).
PR_SET_PDEATHSIG = 1


def die_with_supervisor() -> bool:
    """In a supervised child on Linux: get ``SIGTERM`` when the supervisor dies; whether it applies.

    Only a direct child of the supervisor named in the environment asks (a stale
    value inherited further down is ignored). If the supervisor died before the
    request took effect, the child stops at once.
    """
    supervisor = os.environ.get(SUPERVISOR_PID_ENV)
    if not sys.platform.startswith("linux") or not supervisor or not supervisor.isdigit():
        return False
    if os.getppid() != int(supervisor):
        return False
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0) != 0:
        log.debug("prctl(PR_SET_PDEATHSIG) failed: errno %d", ctypes.get_errno())
        return False
    if os.getppid() != int(supervisor):  # it died in between
        os.kill(os.getpid(), signal.SIGTERM)
    return True


class ChildProcess:
    """One supervised process; its stdout and stderr are read by background threads.

    The child reports through its status file (:mod:`rig.status`, named in its
    environment): it is ready once it appends a ``ready`` event, and its ``result``
    event holds its summary when it stops. Its output is kept only for error messages.
    """

    def __init__(
        self,
        name: str,
        argv: Sequence[str],
        status_file: Path,
        env: Mapping[str, str] | None,
        stop_signal: int,
        ready: bool = True,
    ) -> None:
        self.name = name
        self.argv = list(argv)
        self.stop_signal = stop_signal
        self.status_file = status_file
        self.reports_ready = ready
        self.ready_event: StatusEvent | None = None
        self._tail: collections.deque[str] = collections.deque(maxlen=TAIL_LINES)
        self.popen = subprocess.Popen(
            self.argv,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            bufsize=1,
            env={
                **(os.environ if env is None else env),
                SUPERVISOR_PID_ENV: str(os.getpid()),
                STATUS_FILE_ENV: str(status_file),
            },
            start_new_session=True,
        )
        self._readers = [
            threading.Thread(target=self._read, args=(stream,), daemon=True, name=f"{name}-{label}")
            for stream, label in ((self.popen.stdout, "stdout"), (self.popen.stderr, "stderr"))
        ]
        for reader in self._readers:
            reader.start()

    @property
    def pid(self) -> int:
        return self.popen.pid

    @property
    def returncode(self) -> int | None:
        return self.popen.poll()

    def _read(self, stream: IO[str]) -> None:
        for line in stream:
            line = line.rstrip("\n")
            self._tail.append(line)
            log.debug("%s: %s", self.name, line)
        stream.close()

    def output(self) -> list[str]:
        """The last lines the child wrote (stdout and stderr interleaved)."""
        for reader in self._readers:
            if self.popen.poll() is not None:
                reader.join(timeout=1.0)
        return list(self._tail)

    def last_words(self) -> str:
        """The child's last error line, else its last non-empty output line, for one-line errors."""
        lines = [line.strip() for line in self.output() if line.strip()]
        errors = [line for line in lines if " error: " in line or line.startswith("error: ")]
        return (errors or lines or ["no output"])[-1]

    def events(self, kind: str) -> list[StatusEvent]:
        """The child's own reports of ``kind``, oldest first (a grandchild's never count)."""
        return [
            e for e in read_events(self.status_file) if e.event == kind and e.pid == self.popen.pid
        ]

    def wait_ready(self, timeout: float) -> StatusEvent | None:
        """Block until the child reports ``ready``; returns that report (``None`` if not awaited).

        Raises :class:`ExperimentError`, one line with the child's last words, if it
        exits first or does not report within ``timeout`` seconds.
        """
        if not self.reports_ready:
            return None
        deadline = time.monotonic() + timeout
        while self.ready_event is None:
            ready = self.events(READY)
            if ready:
                self.ready_event = ready[0]
                break
            if self.popen.poll() is not None:
                raise ExperimentError(
                    f"{self.name} exited with code {self.popen.returncode} before it was ready: "
                    f"{self.last_words()}"
                )
            if time.monotonic() > deadline:
                raise ExperimentError(
                    f"{self.name} not ready within {timeout:g} s: {self.last_words()}"
                )
            time.sleep(READY_POLL_S)
        return self.ready_event

    def result(self) -> dict[str, Any] | None:
        """The fields of the child's last ``result`` report, or ``None`` if it made none."""
        results = self.events(RESULT)
        return results[-1].fields if results else None

    def signal_group(self, sig: int) -> None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.popen.pid, sig)

    def stop(self, timeout: float = 5.0) -> int:
        """Stop signal, wait up to ``timeout``, then kill the group; returns the exit code."""
        if self.popen.poll() is None:
            self.signal_group(self.stop_signal)
            try:
                self.popen.wait(timeout)
            except subprocess.TimeoutExpired:
                log.warning(
                    "%s (pid %d) did not stop within %g s: killing it", self.name, self.pid, timeout
                )
                self.signal_group(signal.SIGKILL)
                self.popen.wait()
        # anything the child left in its group goes too
        self.signal_group(signal.SIGKILL)
        for reader in self._readers:
            reader.join(timeout=1.0)
        return self.popen.returncode


class Supervisor:
    """Starts rig processes and guarantees none outlives it.

    Each child reports to its own status file in a private directory of the
    supervisor's (mode 0700, removed when the supervisor stops).

    >>> with Supervisor() as sup:
    ...     tcu = sup.start_rig("rig tcu", ["tcu", "--clock", "lockstep"])
    ...     ...
    ...     sup.stop(tcu)
    ...     tcu.result()["steps"]
    """

    def __init__(self, ready_timeout: float = 30.0, stop_timeout: float = 5.0) -> None:
        self.ready_timeout = ready_timeout
        self.stop_timeout = stop_timeout
        self.children: list[ChildProcess] = []
        self._status_dir: Path | None = None
        self._started = 0

    def _status_file(self, name: str) -> Path:
        if self._status_dir is None:
            self._status_dir = Path(tempfile.mkdtemp(prefix="rig-status-"))
        self._started += 1
        slug = "".join(c if c.isalnum() else "-" for c in name).strip("-")
        return self._status_dir / f"{self._started:03d}-{slug}.jsonl"

    def start(
        self,
        name: str,
        argv: Sequence[str],
        ready: bool = True,
        env: Mapping[str, str] | None = None,
        stop_signal: int = signal.SIGTERM,
        wait: bool = True,
    ) -> ChildProcess:
        """Start ``argv``; with ``ready``, wait for its ``ready`` report (see :mod:`rig.status`).

        ``wait=False`` returns at once; call :meth:`wait_ready` later (to start several at once).
        """
        child = ChildProcess(name, argv, self._status_file(name), env, stop_signal, ready)
        self.children.append(child)
        log.info("started %s (pid %d)", name, child.pid)
        log.debug("%s: %s", name, " ".join(argv))
        if wait:
            self.wait_ready(child)
        return child

    def wait_ready(self, child: ChildProcess) -> StatusEvent | None:
        event = child.wait_ready(self.ready_timeout)
        if event is not None:
            log.info("%s is ready", child.name)
        return event

    def start_rig(self, name: str, rig_args: Sequence[str], **kwargs: Any) -> ChildProcess:
        """Start ``python -m rig RIG_ARGS`` with this interpreter."""
        return self.start(name, [sys.executable, "-m", "rig", *rig_args], **kwargs)

    def stop(self, child: ChildProcess) -> int:
        code = child.stop(self.stop_timeout)
        if child in self.children:
            self.children.remove(child)
        return code

    def check_alive(self) -> None:
        """Raise :class:`ExperimentError` naming the first child that has exited."""
        for child in self.children:
            if child.returncode is not None:
                raise ExperimentError(
                    f"{child.name} exited with code {child.returncode}: {child.last_words()}"
                )

    def stop_all(self) -> None:
        """Stop every child, newest first, and remove the status files; never raises."""
        while self.children:
            child = self.children[-1]
            try:
                self.stop(child)
            except KeyboardInterrupt:
                child.signal_group(signal.SIGKILL)
            except Exception:
                log.exception("stopping %s failed; killing it", child.name)
                child.signal_group(signal.SIGKILL)
                if child in self.children:
                    self.children.remove(child)
        if self._status_dir is not None:
            shutil.rmtree(self._status_dir, ignore_errors=True)
            self._status_dir = None

    def __enter__(self) -> Supervisor:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop_all()


@contextlib.contextmanager
def handle_signals(action: Callable[[int], None], *signums: int) -> Iterator[None]:
    """Within the block, ``action(signum)`` runs for each of ``signums`` received, in a thread.

    The handler only queues the number: a Python handler runs in the main thread between any
    two bytecodes, so one that sets a :class:`threading.Event` deadlocks when the main thread
    was interrupted holding that event's lock (in its ``wait`` or ``clear``), or inside the same
    handler. Bursts are real: a dying supervisor's child gets ``SIGTERM`` once per exiting
    thread, as the kernel reparents it from thread to thread. :class:`queue.SimpleQueue`'s
    ``put`` is reentrant; ``action`` runs in a watcher thread, where taking a lock is safe.
    """
    received: queue.SimpleQueue[int | None] = queue.SimpleQueue()

    def watch() -> None:
        while (signum := received.get()) is not None:
            try:
                action(signum)
            except Exception:  # the signals after it must still be acted on
                log.exception("acting on signal %d", signum)

    watcher = threading.Thread(target=watch, name="rig-signals", daemon=True)
    watcher.start()
    previous = {sig: signal.signal(sig, lambda signum, _: received.put(signum)) for sig in signums}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        received.put(None)  # after what was queued: every signal received is acted on
        watcher.join()


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM as :class:`KeyboardInterrupt` in the main thread, so ``finally`` blocks run.

    Later ones in the block are ignored: one landing in a ``finally`` would cut its clean-up
    short (a dying supervisor sends a burst, see :func:`handle_signals`).
    """

    def interrupt(signum: int, frame: FrameType | None) -> None:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
