"""One lost-connection policy for every daemon (TCU, logger, observer).

:func:`supervise` opens the bus and runs a session on it. When the session
raises :class:`can.CanError` (connection lost on send or receive), it reports
it and either reconnects with exponential back-off (``reconnect=True``) or
raises :class:`~rig.errors.BusError`, so the process exits non-zero.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import TypeVar

import can

from rig.errors import BusError

T = TypeVar("T")

log = logging.getLogger("rig.bus")


def supervise(
    open_fn: Callable[[], can.BusABC],
    session: Callable[[can.BusABC], T],
    *,
    reconnect: bool,
    stop: threading.Event | None = None,
    initial_backoff: float = 0.2,
    max_backoff: float = 5.0,
    logger: logging.Logger = log,
) -> T | None:
    """Run ``session(bus)`` until it returns; returns its result.

    Returns ``None`` if ``stop`` is set while waiting to reconnect. The bus is
    shut down after every session.
    """
    from rig.bus.opener import describe_bus

    stop = stop or threading.Event()
    backoff = initial_backoff
    while not stop.is_set():
        try:
            bus = open_fn()
        except BusError as exc:
            if not reconnect:
                raise
            logger.warning("%s; retrying in %.1f s", exc, backoff)
            stop.wait(backoff)
            backoff = min(2 * backoff, max_backoff)
            continue
        backoff = initial_backoff
        description = describe_bus(bus)
        try:
            return session(bus)
        except can.CanError as exc:
            if not reconnect:
                raise BusError(f"bus lost ({description}): {exc}") from None
            logger.error("bus lost (%s): %s; reconnecting", description, exc)
        finally:
            try:
                bus.shutdown()
            except Exception as exc:  # a dead connection may fail to close; nothing left to save
                logger.debug("closing %s: %s", description, exc)
    return None
