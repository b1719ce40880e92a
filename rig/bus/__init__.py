"""Bus bring-up: open the rig's CAN bus, the loopback hub and its python-can plugin.

- :func:`add_bus_arguments` / :func:`open_bus` / :func:`resolve_bus_config`: python-can's
  flags and configuration, then the bus recorded by ``rig bus up``, then ``vcan0``.
- :func:`describe_bus`: ``"socketcan vcan0"`` or ``"loopback hub 127.0.0.1:PORT"`` for reports.
- :func:`supervise`: the one lost-connection policy (reconnect with back-off, or exit non-zero).
- :class:`HubBus` (python-can interface ``rig_hub``) and :mod:`rig.bus.hub` (the hub server,
  run by ``rig bus up`` or ``rig bus serve``); :mod:`rig.bus.state` (the checked state
  directory); :class:`rig.bus.hub_process.HubProcess` (a hub in a child process, for tests
  and benchmarks).

Names are imported lazily, so the hub process starts without loading python-can.
"""

from __future__ import annotations

from rig.bus.protocol import INTERFACE_NAME as HUB_INTERFACE
from rig.lazy import lazy_exports

_EXPORTS = {
    "HubBus": "rig.bus.hub_client",
    "add_bus_arguments": "rig.bus.opener",
    "describe_bus": "rig.bus.opener",
    "open_bus": "rig.bus.opener",
    "resolve_bus_config": "rig.bus.opener",
    "supervise": "rig.bus.recovery",
}

__all__ = ["HUB_INTERFACE", *_EXPORTS]


__getattr__ = lazy_exports(__name__, globals(), _EXPORTS)
