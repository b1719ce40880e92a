"""``rig monitor``: a live, passive terminal view of the bus, decoded through :mod:`rig.codec`.

- :class:`BusView`: per matrix message the decoded signals, E2E rejects by reason,
  counter gaps, and bounded traces of the duties and pressures (:data:`TRACES`).
- :class:`Receiver` / :func:`monitor`: a receive thread that only receives, and a view
  redrawn at a bounded rate, so the monitor never slows the bus.
"""

from rig.monitor.live import Receiver, monitor, screen_lines
from rig.monitor.view import TRACES, BusView, sparkline

__all__ = ["TRACES", "BusView", "Receiver", "monitor", "screen_lines", "sparkline"]
