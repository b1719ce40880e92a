"""``rig monitor``: a live terminal view of the bus (decoded signals, E2E rejects, traces)."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

log = logging.getLogger("rig.monitor")

#: Width of the plain snapshot when stdout is not a terminal.
PLAIN_WIDTH = 120


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    from rig.bus import add_bus_arguments
    from rig.monitor import DEFAULT_RATE_HZ, MIN_RATE_HZ

    parser = subparsers.add_parser(
        "monitor",
        help="live terminal view of the bus: decoded signals, E2E rejects, pressure traces",
        description=(
            "Listen on the bus (never sending) and show every matrix message decoded, its E2E "
            "rejects by reason and counter gaps, and traces of the commanded duties, the "
            "measured pressures and the observer's predicted and free-run pressure. On a "
            "terminal it redraws in place (q quits); with --plain, or when stdout is not a "
            "terminal, it prints one plain-text snapshot when it stops (after --duration, or "
            "on Ctrl-C / SIGTERM)."
        ),
    )
    add_bus_arguments(parser)
    parser.add_argument(
        "--duration",
        type=_positive_float,
        default=None,
        metavar="S",
        help="stop after S seconds (default: run until q, Ctrl-C or SIGTERM)",
    )
    parser.add_argument(
        "--rate",
        type=_at_least(MIN_RATE_HZ),
        default=DEFAULT_RATE_HZ,
        metavar="HZ",
        help=f"redraws per second at most, {MIN_RATE_HZ:g} or more (default %(default)g)",
    )
    parser.add_argument(
        "--plain",
        action="store_true",
        help="no live screen: print a plain-text snapshot when it stops",
    )
    parser.set_defaults(func=run)


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def _at_least(smallest: float) -> Callable[[str], float]:
    """An argparse type: a finite number no smaller than ``smallest``."""

    def parse(text: str) -> float:
        value = _positive_float(text)
        if value < smallest:
            raise argparse.ArgumentTypeError(f"must be at least {smallest:g}, got {text!r}")
        return value

    return parse


def _can_encode(text: str) -> bool:
    try:
        text.encode(sys.stdout.encoding or "ascii")
    except (UnicodeEncodeError, LookupError):
        return False
    return True


def run(args: argparse.Namespace) -> int:
    from rig.bus import describe_bus, open_bus
    from rig.campaign import handle_signals
    from rig.monitor import BusView, monitor, screen_lines
    from rig.monitor.live import run_screen
    from rig.monitor.view import BLOCKS
    from rig.status import report_ready, report_result

    view = BusView()
    stop = threading.Event()

    plain = args.plain or not (sys.stdout.isatty() and sys.stdin.isatty())
    start = {"cpu": time.process_time(), "wall": time.monotonic()}
    with handle_signals(lambda _: stop.set(), signal.SIGINT, signal.SIGTERM), open_bus(args) as bus:
        name = describe_bus(bus)

        def ready() -> None:
            start.update(cpu=time.process_time(), wall=time.monotonic())
            if plain:  # on the live screen a log line would tear the display
                log.info("monitoring %s", name)
            report_ready(bus=name)

        options: dict[str, Any] = dict(
            duration=args.duration, rate=args.rate, stop=stop, on_ready=ready
        )
        if plain:
            receiver = monitor(bus, view, lambda *_: True, **options)
            elapsed = time.monotonic() - start["wall"]
            unicode = _can_encode(BLOCKS)
            print("\n".join(screen_lines(view, receiver, elapsed, name, PLAIN_WIDTH, unicode)))
        else:
            receiver = run_screen(bus, view, name, **options)
    report_result(
        **view.summary(),
        received=receiver.received,
        dropped=receiver.dropped,
        cpu_s=time.process_time() - start["cpu"],
        wall_s=time.monotonic() - start["wall"],
    )
    return 0
