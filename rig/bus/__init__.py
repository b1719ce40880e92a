"""Bus bring-up: open the rig's CAN bus, the loopback hub and its python-can plugin.

- :func:`add_bus_arguments` / :func:`open_bus` / :func:`resolve_bus_config`: python-can's
  flags and configuration, then the bus recorded by ``rig bus up``, then ``vcan0``.
- :func:`describe_bus`: ``"socketcan vcan0"`` or ``"loopback hub 127.0.0.1:PORT"`` for reports.
- :func:`supervise`: the one lost-connection policy (reconnect with back-off, or exit non-zero).
- :class:`HubBus` (python-can interface ``rig_hub``) and :mod:`rig.bus.hub` (the hub server).
"""

from rig.bus.hub_client import INTERFACE_NAME as HUB_INTERFACE
from rig.bus.hub_client import HubBus
from rig.bus.opener import add_bus_arguments, describe_bus, open_bus, resolve_bus_config
from rig.bus.recovery import supervise

__all__ = [
    "HUB_INTERFACE",
    "HubBus",
    "add_bus_arguments",
    "describe_bus",
    "open_bus",
    "resolve_bus_config",
    "supervise",
]
