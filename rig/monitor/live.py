"""The live side of ``rig monitor``: a receive thread that only receives, and a bounded-rate view.

The receive thread does nothing but ``bus.recv`` and an append to an inbox, so the
bus is drained at the rate frames come, whatever the terminal does. The main thread
wakes at most ``rate`` times a second, decodes what arrived (:class:`BusView`) and
redraws. The monitor never sends: it is a passive listener.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import can

from rig.errors import BusError
from rig.monitor import DEFAULT_RATE_HZ, MIN_RATE_HZ
from rig.monitor.view import BusView

#: Frames held between two redraws before the receive thread drops (and counts) them:
#: 100 s of the rig's traffic, so only a stalled main thread ever reaches it.
MAX_INBOX = 32_768
#: Longest ``recv`` wait, so a stop request is seen promptly.
RECV_TIMEOUT_S = 0.1


class Receiver(threading.Thread):
    """Drains ``bus`` into :attr:`inbox` until :meth:`stop`; counts what overflows.

    After :meth:`stop` it still takes the frames that have already arrived, then ends.

    A bus error (the connection lost) ends the thread and is kept in :attr:`error`.
    """

    def __init__(self, bus: can.BusABC, max_inbox: int = MAX_INBOX) -> None:
        super().__init__(name="rig-monitor-rx", daemon=True)
        self.bus = bus
        self.inbox: deque[can.Message] = deque()
        self.max_inbox = max_inbox
        self.received = 0
        self.dropped = 0
        self.error: str | None = None
        self.receiving = threading.Event()
        self._stopping = threading.Event()

    def run(self) -> None:
        recv, inbox = self.bus.recv, self.inbox
        self.receiving.set()
        try:
            while True:
                # Once stopping, take what has already arrived, then end.
                stopping = self._stopping.is_set()
                msg = recv(0.0 if stopping else RECV_TIMEOUT_S)
                if msg is None:
                    if stopping:
                        break
                    continue
                self.received += 1
                if len(inbox) < self.max_inbox:
                    inbox.append(msg)
                else:
                    self.dropped += 1
        except can.CanError as exc:
            self.error = str(exc)

    def take(self) -> list[can.Message]:
        """Everything received since the last call, oldest first."""
        inbox, taken = self.inbox, []
        while inbox:
            taken.append(inbox.popleft())
        return taken

    def stop(self) -> None:
        self._stopping.set()


def monitor(
    bus: can.BusABC,
    view: BusView,
    draw: Callable[[BusView, Receiver, float], bool],
    *,
    duration: float | None = None,
    rate: float = DEFAULT_RATE_HZ,
    stop: threading.Event | None = None,
    on_ready: Callable[[], None] | None = None,
) -> Receiver:
    """Listen on ``bus`` and call ``draw(view, receiver, elapsed)`` at most ``rate`` times a second.

    Ends after ``duration`` seconds, when ``stop`` is set, or when ``draw`` returns
    ``False``; the view then holds every frame received. Raises :class:`BusError`
    if the bus connection is lost. ``on_ready`` is called once the receive thread runs.
    ``rate`` below :data:`MIN_RATE_HZ` is a :class:`ValueError`.
    """
    if not rate >= MIN_RATE_HZ:
        raise ValueError(f"rate {rate!r}: at least {MIN_RATE_HZ:g} redraws per second")
    stop = stop if stop is not None else threading.Event()
    receiver = Receiver(bus)
    receiver.start()
    receiver.receiving.wait()
    if on_ready is not None:
        on_ready()
    started = time.monotonic()
    period = 1.0 / rate
    try:
        while True:
            now = time.monotonic()
            elapsed = now - started
            view.feed_all(receiver.take())
            if receiver.error is not None:
                raise BusError(f"lost the bus after {receiver.received} frames: {receiver.error}")
            if not draw(view, receiver, elapsed):
                break
            if duration is not None and elapsed >= duration:
                break
            wait = period - (time.monotonic() - now)
            if duration is not None:
                wait = min(wait, duration - (time.monotonic() - started))
            if stop.wait(max(wait, 0.0)):
                break
    finally:
        receiver.stop()
        receiver.join()
        view.feed_all(receiver.take())
    return receiver


def screen_lines(
    view: BusView, receiver: Receiver, elapsed: float, bus: str, width: int, unicode: bool
) -> list[str]:
    """The header (bus, time, frames received and dropped) and the view, as text lines."""
    rate = receiver.received / elapsed if elapsed > 0 else 0.0
    header = (
        f"rig monitor on {bus}: {elapsed:.1f} s, {receiver.received} frames "
        f"({rate:.0f}/s), {receiver.dropped} dropped by the monitor"
    )
    return [header[:width], *view.lines(width, unicode)]


def run_screen(bus: can.BusABC, view: BusView, name: str, **options: Any) -> Receiver:
    """:func:`monitor` drawn on the terminal with curses, redrawn in place; ``q`` quits.

    ``options`` are :func:`monitor`'s keywords (``duration``, ``rate``, ``stop``, ``on_ready``).
    """
    import curses

    def live(screen: Any) -> Receiver:
        screen.nodelay(True)
        with contextlib.suppress(curses.error):  # a terminal without cursor visibility control
            curses.curs_set(0)

        def draw(view: BusView, receiver: Receiver, elapsed: float) -> bool:
            height, width = screen.getmaxyx()
            lines = screen_lines(view, receiver, elapsed, name, width - 1, unicode=True)
            screen.erase()
            # A terminal resized to a few cells refuses some writes: show what fits.
            with contextlib.suppress(curses.error):
                for row, line in enumerate([*lines[: height - 1], "q quits"]):
                    screen.addnstr(row, 0, line, width - 1)
            screen.refresh()
            return screen.getch() not in (ord("q"), ord("Q"))

        return monitor(bus, view, draw, **options)

    return curses.wrapper(live)
