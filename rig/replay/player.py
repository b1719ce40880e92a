"""Send a schedule of frames on a bus at their absolute deadlines."""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import logging
import sys
import threading
import time
from array import array
from collections.abc import Callable, Iterable

import can

from rig.errors import BusError
from rig.replay.timing import TimingReport

#: Wake this long before a deadline and spin the rest: time.sleep overshoots by
#: tens of microseconds on Linux, a short spin makes the send instant exact. The
#: spin is kept short so the scheduler still treats the player as a sleeper on a
#: busy machine (a long spin gets it preempted, which costs far more).
SPIN_MARGIN = 0.0002
#: Timer slack asked for the playing thread (Linux default 50 us), in nanoseconds.
TIMER_SLACK_NS = 1000
#: Longest single sleep, so a stop request is seen promptly.
MAX_SLEEP = 0.1
#: The first frame is scheduled this long after playback starts.
START_LEAD = 0.002
#: A wait longer than this (an idle gap in the log) is announced, so it never looks like a hang.
NOTICE_WAIT_S = 5.0

log = logging.getLogger("rig.replay")


def reduce_timer_slack(nanoseconds: int = TIMER_SLACK_NS) -> bool:
    """Ask Linux to wake this thread's sleeps within ``nanoseconds`` (``prctl(PR_SET_TIMERSLACK)``).

    Returns ``False`` where that is not available; playback then just spins longer.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        return libc.prctl(29, ctypes.c_ulong(nanoseconds), 0, 0, 0) == 0  # 29: PR_SET_TIMERSLACK
    except (OSError, AttributeError):
        return False


def wait_until(
    deadline: float,
    clock: Callable[[], float] = time.perf_counter,
    spin_margin: float = SPIN_MARGIN,
    stop: threading.Event | None = None,
) -> bool:
    """Wait until ``clock() >= deadline``: sleep, then spin the last ``spin_margin``.

    Returns ``False`` if ``stop`` was set before the deadline.
    """
    while True:
        remaining = deadline - clock()
        if remaining <= spin_margin:
            break
        if stop is not None and stop.is_set():
            return False
        time.sleep(min(remaining - spin_margin, MAX_SLEEP))
    while clock() < deadline:
        pass
    return not (stop is not None and stop.is_set())


class Replayer:
    """Send scheduled frames on ``bus`` and measure each send's timing error.

    :param bus: any python-can bus.
    :param stop: set it (from a signal handler or another thread) to end early.
    :param clock: monotonic clock in seconds.

    CAN FD frames (``is_fd``, or more than 8 data bytes) are sent only if the bus
    carries FD (``bus.protocol`` is CAN FD, e.g. opened with ``--fd``); otherwise
    they are skipped and counted in the report's ``skipped_fd``.
    """

    def __init__(
        self,
        bus: can.BusABC,
        *,
        stop: threading.Event | None = None,
        clock: Callable[[], float] = time.perf_counter,
        spin_margin: float = SPIN_MARGIN,
    ) -> None:
        self.bus = bus
        self.stop = stop if stop is not None else threading.Event()
        self.clock = clock
        self.spin_margin = spin_margin
        self.carries_fd = bus.protocol in (can.CanProtocol.CAN_FD, can.CanProtocol.CAN_FD_NON_ISO)

    def play(self, frames: Iterable[tuple[float, can.Message]]) -> TimingReport:
        """Send ``(offset, message)`` pairs (see :func:`rig.replay.schedule`).

        Deadlines are ``t0 + offset`` with one ``t0`` for the whole run; a frame
        that is already late is sent at once and the next keeps its own deadline.
        Raises :class:`~rig.errors.BusError` if a send fails.
        """
        reduce_timer_slack()
        # Keep collector pauses out of the schedule: what exists now is never scanned again.
        gc.collect()
        gc.freeze()
        offsets = array("d")
        errors = array("d")
        t0: float | None = None
        completed = True
        skipped_fd = 0
        for offset, message in frames:
            if not self.carries_fd and (message.is_fd or len(message.data) > 8):
                skipped_fd += 1
                continue
            if t0 is None:
                t0 = self.clock() + START_LEAD
            deadline = t0 + offset
            if deadline - self.clock() > NOTICE_WAIT_S:
                log.info(
                    "waiting %.1f s after %d frames: an idle gap in the log (--skip-gaps S "
                    "shortens it)",
                    deadline - self.clock(),
                    len(errors),
                )
            if not wait_until(deadline, self.clock, self.spin_margin, self.stop):
                completed = False
                break
            sent_at = self.clock()
            try:
                self.bus.send(message)
            except can.CanError as exc:
                raise BusError(
                    f"send failed after {len(errors)} replayed frames "
                    f"(frame 0x{message.arbitration_id:X}): {exc}"
                ) from exc
            offsets.append(offset)
            errors.append(sent_at - deadline)
        return TimingReport.from_samples(offsets, errors, completed, skipped_fd)
