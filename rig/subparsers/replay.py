"""``rig replay FILE``: play a recorded log back onto the bus with its original timing."""

from __future__ import annotations

import argparse
import itertools
import logging
import signal
import threading
from pathlib import Path

from rig.campaign import handle_signals
from rig.errors import BusError, ConfigError, LogFormatError

log = logging.getLogger("rig.replay")


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    from rig.bus import add_bus_arguments
    from rig.replay.schedule import MAX_GAP_S

    parser = subparsers.add_parser(
        "replay",
        help="play a recorded log back onto the bus with its original timing",
        description=(
            "Play FILE (any format `rig log` writes, or a candump log) back onto the bus on a "
            "drift-free absolute schedule, and report the timing error at exit."
        ),
    )
    parser.add_argument("file", type=Path, metavar="FILE", help="the log to replay")
    add_bus_arguments(parser)
    parser.add_argument(
        "--speed",
        type=_positive_float,
        default=1.0,
        metavar="X",
        help="playback speed factor (default 1: original timing)",
    )
    parser.add_argument(
        "--loop",
        type=_non_negative_int,
        default=1,
        metavar="N",
        help="play the log N times, 0 for ever (default 1)",
    )
    parser.add_argument(
        "--only",
        type=_names,
        default=None,
        metavar="MSG[,MSG]",
        help="send only these DBC messages, e.g. HIL_DutyCmd",
    )
    parser.add_argument(
        "--skip-gaps",
        type=_positive_float,
        default=None,
        metavar="S",
        help=(
            "shorten idle gaps longer than S seconds (recorded time) to S, and play a timestamp "
            "that jumps back more than S right after the frame before it"
        ),
    )
    parser.add_argument(
        "--max-gap",
        type=_positive_float,
        default=MAX_GAP_S,
        metavar="S",
        help=(
            "without --skip-gaps, a timestamp jump longer than S seconds (recorded time) is an "
            "error (default %(default)g)"
        ),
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


def _non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {text!r}")
    return value


def _names(text: str) -> list[str]:
    names = [name.strip() for name in text.split(",") if name.strip()]
    if not names:
        raise argparse.ArgumentTypeError("expected one or more message names, e.g. HIL_DutyCmd")
    return names


def resolve_ids(names: list[str]) -> set[int]:
    """Frame ids of DBC message ``names``; an unknown name is a :class:`ConfigError`."""
    from rig.codec import Codec

    codec = Codec()
    unknown = [name for name in names if name not in codec.message_names]
    if unknown:
        known = ", ".join(sorted(codec.message_names))
        raise ConfigError(
            f"--only: no message {', '.join(map(repr, unknown))} in the DBC (known: {known})"
        )
    return {codec.frame_id(name) for name in names}


def run(args: argparse.Namespace) -> int:
    from rig.bus import open_bus
    from rig.logio import read_frames
    from rig.replay import Replayer, schedule
    from rig.status import report_result

    path: Path = args.file
    ids = resolve_ids(args.only) if args.only else None
    passes = (
        read_frames(path) for _ in (itertools.count() if args.loop == 0 else range(args.loop))
    )
    frames = schedule(
        passes,
        speed=args.speed,
        skip_gaps=args.skip_gaps,
        max_gap=args.max_gap,
        arbitration_ids=ids,
        source=str(path),
    )
    # Read the first frame before opening the bus: a bad file fails fast, with nothing sent.
    first = next(frames, None)
    if first is None:
        what = f" matching --only {','.join(args.only)}" if args.only else ""
        raise LogFormatError(f"{path}: no frames{what} to replay")

    stop = threading.Event()
    stopped_by: list[int] = []

    def on_signal(signum: int) -> None:
        stopped_by.append(signum)
        stop.set()

    with handle_signals(on_signal, signal.SIGINT, signal.SIGTERM), open_bus(args) as bus:
        log.info("replaying %s onto %s at %gx", path, bus.channel_info, args.speed)
        report = Replayer(bus, stop=stop).play(itertools.chain([first], frames))
    log.info("%s", report.summary())
    report_result(**report.as_dict())
    if stopped_by:
        return 128 + stopped_by[0]
    if report.frames == 0 and report.skipped_fd:
        raise BusError(
            f"{path}: nothing replayed: every frame ({report.skipped_fd}) is CAN FD and the "
            "bus is classic CAN (open it with --fd)"
        )
    return 0
