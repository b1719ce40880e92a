"""``rig monitor``: a live, passive terminal view of the bus, decoded through :mod:`rig.codec`.

- :class:`BusView`: per matrix message the decoded signals, E2E rejects by reason,
  counter gaps, and bounded traces of the duties and pressures (:data:`TRACES`).
- :class:`Receiver` / :func:`monitor`: a receive thread that only receives, and a view
  redrawn at a bounded rate, so the monitor never slows the bus.

The classes are imported lazily, so ``rig --help`` does not load python-can and the codec.
"""

from rig.lazy import lazy_exports

#: Default redraws per second.
DEFAULT_RATE_HZ = 10.0
#: Fewest redraws per second: one in 1000 s. The wait between redraws must stay a time the
#: event's timer can take (1e-300 Hz is a 1e300 s wait, an OverflowError).
MIN_RATE_HZ = 0.001

_EXPORTS = {
    "Receiver": "rig.monitor.live",
    "monitor": "rig.monitor.live",
    "screen_lines": "rig.monitor.live",
    "TRACES": "rig.monitor.view",
    "BusView": "rig.monitor.view",
    "sparkline": "rig.monitor.view",
}
__getattr__ = lazy_exports(__name__, globals(), _EXPORTS)

__all__ = ["DEFAULT_RATE_HZ", "MIN_RATE_HZ", *_EXPORTS]
