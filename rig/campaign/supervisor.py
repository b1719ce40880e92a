"""Child-process supervision: start with a ready handshake, stop a whole process group.

Every child runs in its own session (its own process group), so a Ctrl-C on the
terminal reaches only the supervisor, which then stops the children in order:
the stop signal first, then ``SIGKILL`` for the group after a grace period.
Use :class:`Supervisor` as a context manager so that happens on any exit path.
If the supervisor itself is killed (``SIGKILL``, no exit path at all), Linux
sends each rig child ``SIGTERM``: the child asks for it at start-up
(:func:`die_with_supervisor`, ``prctl(PR_SET_PDEATHSIG)``), so it stops cleanly
and keeps what it recorded.
"""

from __future__ import annotations

import collections
import contextlib
import ctypes
import logging
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence

from rig.errors import ExperimentError

log = logging.getLogger(__name__)

#: Lines of each child's output kept for error messages.
TAIL_LINES = 40
#: Each child's environment names its supervisor's pid, so the child can follow it.
SUPERVISOR_PID_ENV = "RIG_SUPERVISOR_PID"
#: ``prctl`` option: the signal the kernel sends when the parent dies (linux/prctl.h).
PR_SET_PDEATHSIG = 1


def die_with_supervisor() -> bool:
    """In a supervised child on Linux: get ``SIGTERM`` when the supervisor dies. Returns whether it applies.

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

    The child is ready once a line on either stream matches the ``ready`` regex.
    """

    def __init__(
        self, name: str, argv: Sequence[str], ready: str | None, env: dict | None, stop_signal: int
    ) -> None:
        self.name = name
        self.argv = list(argv)
        self.stop_signal = stop_signal
        self._ready_re = re.compile(ready) if ready else None
        self.ready_line: str | None = None
        self._ready = threading.Event()
        self._tail: collections.deque[str] = collections.deque(maxlen=TAIL_LINES)
        self.popen = subprocess.Popen(
            self.argv,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            bufsize=1,
            env={**(os.environ if env is None else env), SUPERVISOR_PID_ENV: str(os.getpid())},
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

    def _read(self, stream) -> None:
        for line in stream:
            line = line.rstrip("\n")
            self._tail.append(line)
            log.debug("%s: %s", self.name, line)
            if (
                self._ready_re is not None
                and not self._ready.is_set()
                and self._ready_re.search(line)
            ):
                self.ready_line = line
                self._ready.set()
        stream.close()

    def output(self) -> list[str]:
        """The last lines the child wrote (stdout and stderr interleaved)."""
        for reader in self._readers:
            if self.popen.poll() is not None:
                reader.join(timeout=1.0)
        return list(self._tail)

    def last_words(self) -> str:
        """The child's last error line, else its last non-empty output line, for one-line error messages."""
        lines = [line.strip() for line in self.output() if line.strip()]
        errors = [line for line in lines if " error: " in line or line.startswith("error: ")]
        return (errors or lines or ["no output"])[-1]

    def wait_ready(self, timeout: float) -> str:
        """Block until the ready line; raise :class:`ExperimentError` if the child dies or times out."""
        if self._ready_re is None:
            return ""
        deadline = time.monotonic() + timeout
        while not self._ready.wait(0.05):
            if self.popen.poll() is not None:
                raise ExperimentError(
                    f"{self.name} exited with code {self.popen.returncode} before it was ready: {self.last_words()}"
                )
            if time.monotonic() > deadline:
                raise ExperimentError(
                    f"{self.name} not ready within {timeout:g} s: {self.last_words()}"
                )
        return self.ready_line or ""

    def signal_group(self, sig: int) -> None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.popen.pid, sig)

    def stop(self, timeout: float = 5.0) -> int:
        """Send the stop signal, wait up to ``timeout``, then kill the group. Returns the exit code."""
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

    >>> with Supervisor() as sup:
    ...     tcu = sup.start_rig("rig tcu", ["tcu", "--clock", "lockstep"])
    ...     ...
    """

    def __init__(self, ready_timeout: float = 30.0, stop_timeout: float = 5.0) -> None:
        self.ready_timeout = ready_timeout
        self.stop_timeout = stop_timeout
        self.children: list[ChildProcess] = []

    def start(
        self,
        name: str,
        argv: Sequence[str],
        ready: str | None = r"\bready\b",
        env: dict | None = None,
        stop_signal: int = signal.SIGTERM,
        wait: bool = True,
    ) -> ChildProcess:
        """Start ``argv`` and wait for an output line matching ``ready`` (a regex; ``None``: no wait).

        ``wait=False`` returns at once; call :meth:`wait_ready` later (to start several in parallel).
        """
        child = ChildProcess(name, argv, ready, env, stop_signal)
        self.children.append(child)
        log.info("started %s (pid %d)", name, child.pid)
        log.debug("%s: %s", name, " ".join(argv))
        if wait:
            self.wait_ready(child)
        return child

    def wait_ready(self, child: ChildProcess) -> None:
        child.wait_ready(self.ready_timeout)
        log.info("%s is ready", child.name)

    def start_rig(self, name: str, rig_args: Sequence[str], **kwargs) -> ChildProcess:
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
        """Stop every child, newest first; never raises, even when interrupted again."""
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

    def __enter__(self) -> Supervisor:
        return self

    def __exit__(self, *exc_info) -> None:
        self.stop_all()


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Turn SIGTERM into :class:`KeyboardInterrupt` in the main thread, so ``finally`` blocks run."""

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
