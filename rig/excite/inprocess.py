"""A lockstep TCU in a thread of this process, for running senders without processes.

:func:`lockstep_tcu` runs :class:`rig.tcu.TcuRunner` on a private channel of
python-can's ``virtual`` bus, so a test or a tuning sweep can drive the real
:class:`~rig.excite.exciter.Exciter` or :class:`~rig.control.loop.ControlLoop` against
the real TCU core in milliseconds per experiment. Everything on the wire is as between
processes; only the process boundary is missing.
"""

from __future__ import annotations

import threading
import uuid
from collections.abc import Iterator
from contextlib import contextmanager

import can

from rig.tcu import TcuConfig, TcuCore, TcuRunner
from rig.vocab import Clock


@contextmanager
def lockstep_tcu(plant, prefix: str = "tcu") -> Iterator[tuple[str, TcuRunner]]:
    """``(channel, runner)``: a lockstep TCU on ``plant`` answering on a fresh virtual channel.

    ``plant`` is anything with the plant's ``step(pcsv, sol)`` and ``reset(...)``. Open
    the sender's side with ``can.Bus(interface="virtual", channel=channel)``. The runner
    is stopped and its thread joined on the way out.
    """
    channel = f"{prefix}-{uuid.uuid4()}"
    bus = can.Bus(interface="virtual", channel=channel)
    runner = TcuRunner(bus, TcuCore(plant, TcuConfig(clock=Clock.LOCKSTEP)))
    thread = threading.Thread(target=runner.run, daemon=True)
    thread.start()
    try:
        yield channel, runner
    finally:
        runner.stop()
        thread.join(5)
        bus.shutdown()
