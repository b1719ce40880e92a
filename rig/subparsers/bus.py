"""``rig bus up | down | status``: bring up the rig's CAN bus and tell which one is in use."""

from __future__ import annotations

import argparse
import sys

from rig.bus import HUB_INTERFACE, service, socketcan
from rig.errors import BusError


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "bus",
        help="bring up, stop or show the rig's CAN bus (vcan0 or the loopback hub)",
        description="vcan0 where SocketCAN is available, otherwise a cross-process loopback hub "
        "(127.0.0.1 only) running in the background; every rig command uses it by default.",
    )
    actions = parser.add_subparsers(dest="bus_action", metavar="ACTION")
    actions.required = True
    up = actions.add_parser(
        "up", help="create and raise vcan0, or start the loopback hub (idempotent)"
    )
    up.add_argument(
        "--kind",
        choices=service.KINDS,
        default="auto",
        help="auto (default): vcan0 if SocketCAN works, else the hub; socketcan or hub to force one",
    )
    up.add_argument(
        "--port", type=int, default=0, help="hub TCP port on 127.0.0.1 (default: any free port)"
    )
    up.set_defaults(func=_up)
    down = actions.add_parser("down", help="stop the hub (or delete the vcan0 that `up` created)")
    down.set_defaults(func=_down)
    status = actions.add_parser("status", help="which bus rig commands use; exits 1 if none works")
    status.set_defaults(func=_status)


def _up(args: argparse.Namespace) -> int:
    result = service.bus_up(args.kind, port=args.port)
    for note in result.notes:
        print(f"rig bus: {note}", file=sys.stderr)
    state = "already up" if result.already_up else "up"
    print(f"{service.describe_record(result.record)}: {state}")
    if result.record["interface"] == HUB_INTERFACE:
        print(f"python-can tools: -i {HUB_INTERFACE} -c {result.record['channel']}")
    return 0


def _down(args: argparse.Namespace) -> int:
    description = service.bus_down()
    print(f"{description}: stopped" if description else "no bus was up")
    return 0


def _status(args: argparse.Namespace) -> int:
    from rig.bus import (
        resolve_bus_config,
    )  # python-can's configuration; `up` and `down` run without it

    try:
        config, source = resolve_bus_config()
    except BusError as exc:
        print(f"no bus: {exc}")
        return 1
    interface, channel = config["interface"], config.get("channel")
    print(f"bus: {interface} {channel} (from {source})")
    if interface == HUB_INTERFACE:
        try:
            stats = service.hub_stats(str(channel))
        except BusError as exc:
            print(f"not running: {exc}; run `rig bus up`")
            return 1
        print(
            f"loopback hub {channel}: pid {stats['pid']}, {stats['clients']} clients, "
            f"{stats['frames_relayed']} frames relayed, {stats['slow_client_disconnects']} slow clients dropped"
        )
    elif interface == "socketcan":
        if not socketcan.interface_exists(str(channel)):
            print(f"not running: {channel} does not exist; run `rig bus up`")
            return 1
        print(f"{channel}: {'up' if socketcan.interface_is_up(str(channel)) else 'down'}")
        if not socketcan.interface_is_up(str(channel)):
            return 1
    return 0
