"""``rig bus up | down | status | serve``: bring up the rig's CAN bus, tell which one is in use,
or run the loopback hub in the foreground."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rig.bus import HUB_INTERFACE, hub, service, socketcan, state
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
        help="auto (default): vcan0 if SocketCAN works, else the hub; socketcan or hub to force "
        "one",
    )
    up.add_argument(
        "--port", type=int, default=0, help="hub TCP port on 127.0.0.1 (default: any free port)"
    )
    up.set_defaults(func=_up)
    down = actions.add_parser("down", help="stop the hub (or delete the vcan0 that `up` created)")
    down.set_defaults(func=_down)
    status = actions.add_parser("status", help="which bus rig commands use; exits 1 if none works")
    status.set_defaults(func=_status)
    serve = actions.add_parser(
        "serve",
        help="run the loopback hub in the foreground (for a service manager; `up` starts it "
        "in the background)",
    )
    serve.add_argument(
        "--host", default="127.0.0.1", help="loopback address to bind (default 127.0.0.1)"
    )
    serve.add_argument("--port", type=int, default=0, help="TCP port (default: any free port)")
    serve.add_argument(
        "--ready-file",
        type=Path,
        help="write {host, port, pid[, token]} (or {error}) here once listening (mode 0600)",
    )
    serve.add_argument(
        "--ready-fd",
        type=int,
        help="write the same as one line to this inherited descriptor, then close it "
        "(how `rig bus up` starts the hub)",
    )
    serve.add_argument(
        "--auth",
        action="store_true",
        help="make up a token that clients must present to join (written to the ready file)",
    )
    serve.add_argument(
        "--max-queue-frames",
        type=int,
        default=hub.DEFAULT_MAX_QUEUE_FRAMES,
        help="disconnect a client with more frames than this waiting to be sent to it "
        "(default %(default)s)",
    )
    serve.add_argument(
        "--hello-timeout",
        type=float,
        default=hub.DEFAULT_HELLO_TIMEOUT_S,
        help="drop a connection that has not joined within this many seconds (default %(default)s)",
    )
    serve.add_argument(
        "--max-rate",
        type=float,
        default=hub.DEFAULT_MAX_RATE,
        help="records taken from one client per second at most (default %(default)s)",
    )
    serve.add_argument(
        "--burst",
        type=int,
        default=hub.DEFAULT_BURST,
        help="records taken from one client before the others' turn (default %(default)s)",
    )
    serve.set_defaults(func=_serve)


def _up(args: argparse.Namespace) -> int:
    result = service.bus_up(args.kind, port=args.port)
    for note in result.notes:
        print(f"rig bus: {note}", file=sys.stderr)
    condition = "already up" if result.already_up else "up"
    print(f"{service.describe_record(result.record)}: {condition}")
    if result.record["interface"] == HUB_INTERFACE:
        print(f"python-can tools: -i {HUB_INTERFACE} -c {result.record['channel']}")
    return 0


def _down(args: argparse.Namespace) -> int:
    description = service.bus_down()
    print(f"{description}: stopped" if description else "no bus was up")
    return 0


def _serve(args: argparse.Namespace) -> int:
    return service.run_hub(
        args.host,
        args.port,
        ready_file=args.ready_file,
        ready_fd=args.ready_fd,
        auth=args.auth,
        max_queue_frames=args.max_queue_frames,
        hello_timeout=args.hello_timeout,
        max_rate=args.max_rate,
        burst=args.burst,
    )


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
            recorded = state.read_recorded_bus() if source == "rig bus up" else None
            if recorded is not None and recorded["channel"] == channel:
                stats = service.recorded_hub_stats(recorded)
            else:
                stats = service.hub_stats(str(channel))
        except BusError as exc:
            print(f"not running: {exc}; run `rig bus up`")
            return 1
        print(
            f"loopback hub {channel}: pid {stats['pid']}, {stats['clients']} clients, "
            f"{stats['frames_relayed']} frames relayed, "
            f"{stats['malformed_records']} malformed records dropped, "
            f"{stats['slow_client_disconnects']} slow clients dropped"
        )
    elif interface == "socketcan":
        if not socketcan.interface_exists(str(channel)):
            print(f"not running: {channel} does not exist; run `rig bus up`")
            return 1
        print(f"{channel}: {'up' if socketcan.interface_is_up(str(channel)) else 'down'}")
        if not socketcan.interface_is_up(str(channel)):
            return 1
    return 0
