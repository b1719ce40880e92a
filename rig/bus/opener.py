"""Open the CAN bus a rig command should use.

Resolution order, following python-can's conventions:

1. explicit flags (``-i/-c/-b/--bus-kwargs`` from :func:`add_bus_arguments`) and keyword overrides;
2. python-can's configuration (``CAN_INTERFACE``/``CAN_CHANNEL``/``CAN_BITRATE``/``CAN_CONFIG``,
   ``~/can.conf``, ``/etc/can.conf``, ``~/.canrc`` ... via :func:`can.util.load_config`);
3. the bus that ``rig bus up`` recorded in the state directory;
4. SocketCAN ``vcan0`` if it exists;
5. otherwise a :class:`~rig.errors.BusError` telling to run ``rig bus up``.
"""

from __future__ import annotations

import argparse
from typing import Any

import can
import can.cli
import can.util
from can.interfaces import BACKENDS

from rig.bus.hub_client import INTERFACE_NAME, HubBus
from rig.bus.socketcan import DEFAULT_VCAN, interface_exists, socketcan_supported
from rig.bus.state import read_recorded_bus
from rig.errors import BusError

_NAMESPACE_KEYS = ("interface", "channel", "bitrate", "fd", "data_bitrate", "can_filters", "timing")


def add_bus_arguments(parser: argparse.ArgumentParser, *, filter_arg: bool = False) -> None:
    """python-can's standard bus flags (``-i``, ``-c``, ``-b``, ``--bus-kwargs``, data phase)."""
    can.cli.add_bus_arguments(parser, filter_arg=filter_arg)


def _explicit_config(args: argparse.Namespace | None, overrides: dict[str, Any]) -> dict[str, Any]:
    config: dict[str, Any] = {}
    if args is not None:
        for key in _NAMESPACE_KEYS:
            if key in args and getattr(args, key) is not None:
                config[key] = getattr(args, key)
        config.update(getattr(args, "bus_kwargs", None) or {})
    config.update({key: value for key, value in overrides.items() if value is not None})
    return config


def _python_can_names_an_interface() -> bool:
    sources = (can.rc, can.util.load_environment_config(), can.util.load_file_config())
    return any(source.get("interface") or source.get("bustype") for source in sources)


def _load(config: dict[str, Any], source: str) -> dict[str, Any]:
    try:
        return dict(can.util.load_config(config=config))
    except (can.CanInterfaceNotImplementedError, ValueError, TypeError) as exc:
        raise BusError(f"bad bus configuration from {source}: {exc}") from None


def resolve_bus_config(
    args: argparse.Namespace | None = None, **overrides: Any
) -> tuple[dict[str, Any], str]:
    """The python-can bus configuration to open, and where it came from."""
    explicit = _explicit_config(args, overrides)
    if explicit.get("interface"):
        return _load(explicit, "the command line"), "command line"
    if _python_can_names_an_interface():
        return _load(explicit, "python-can configuration"), "python-can configuration"
    recorded = read_recorded_bus()
    if recorded is not None:
        config = {"interface": recorded["interface"], "channel": recorded["channel"], **explicit}
        return _load(config, "`rig bus up`"), "rig bus up"
    if socketcan_supported() and interface_exists(DEFAULT_VCAN):
        config = {"interface": "socketcan", "channel": DEFAULT_VCAN, **explicit}
        return _load(config, "default vcan0"), f"existing {DEFAULT_VCAN}"
    raise BusError(
        "no CAN bus configured: run `rig bus up` (or pass -i/-c, set CAN_INTERFACE/CAN_CHANNEL, "
        "or write ~/can.conf)"
    )


def open_bus(args: argparse.Namespace | None = None, **overrides: Any) -> can.BusABC:
    """Open the bus chosen by :func:`resolve_bus_config`; failures raise :class:`BusError`."""
    config, source = resolve_bus_config(args, **overrides)
    interface = config.pop("interface")
    channel = config.pop("channel", None)
    try:
        return can.Bus(channel=channel, interface=interface, ignore_config=True, **config)
    except (
        Exception
    ) as exc:  # python-can backends raise many kinds (OSError, CanError, ImportError...)
        hint = " (run `rig bus up` again)" if source == "rig bus up" else ""
        raise BusError(f"cannot open {interface} {channel} (from {source}): {exc}{hint}") from None


def describe_bus(bus: can.BusABC) -> str:
    """A short description for reports: ``socketcan vcan0``, ``loopback hub 127.0.0.1:PORT``."""
    if isinstance(bus, HubBus):
        return f"loopback hub {bus.address}"
    cls = type(bus)
    interface = next(
        (
            name
            for name, (module, attr) in BACKENDS.items()
            if module == cls.__module__ and attr == cls.__name__
        ),
        cls.__name__,
    )
    if interface == INTERFACE_NAME:
        return f"loopback hub {bus.channel_info}"
    channel = getattr(bus, "channel_id", None)  # virtual
    if channel is None:
        channel = getattr(bus, "channel", None)
    if not isinstance(channel, (str, int)):
        channel = bus.channel_info
    return f"{interface} {channel}"
