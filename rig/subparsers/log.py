"""``rig log``: record every frame on the bus to a log file, with a sidecar JSON."""

from __future__ import annotations

import argparse
import gc
import hashlib
import json
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import can

import rig
from rig import status
from rig.bus import add_bus_arguments, describe_bus, open_bus, supervise
from rig.campaign import handle_signals
from rig.errors import BusError, ConfigError, LogFormatError
from rig.logio import WRITE_SUFFIXES, Recorder, read_sidecar, write_sidecar
from rig.logio.e2e import E2EGapCounter
from rig.logio.recorder import recover_journal
from rig.logio.replace import ReplacedLog


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "log",
        help="record every frame on the bus (.log candump, .asc, .blf, .csv, .mf4)",
        description="Record every frame on the bus with its timestamp until SIGTERM/SIGINT, "
        "then flush, write the sidecar <FILE>.json (bus, DBC hash, start and stop times, "
        "frames recorded, E2E counter gaps, and the experiment metadata given with --meta) and "
        "report frames recorded and E2E counter gaps. The file is flushed at least every "
        "second, so after a SIGKILL it is readable up to the last flush. An existing FILE is "
        "never overwritten without --force.",
    )
    target = parser.add_mutually_exclusive_group(required=True)
    target.add_argument(
        "-o",
        "--output",
        type=Path,
        metavar="FILE",
        help=f"log file; the format follows the suffix ({' '.join(WRITE_SUFFIXES)})",
    )
    parser.add_argument(
        "--force",
        action="store_true",
        help="replace an existing FILE (and its sidecar): the old one is moved aside once the "
        "bus is open, and deleted only when the new recording has ended cleanly",
    )
    target.add_argument(
        "--recover",
        type=Path,
        metavar="FILE",
        help="build the .mf4 FILE from the journal its interrupted recording left, then exit",
    )
    parser.add_argument(
        "--file-size",
        type=int,
        default=0,
        metavar="BYTES",
        help="rotate to a new file when this size is reached (.log .asc .blf .csv)",
    )
    parser.add_argument(
        "--meta",
        metavar="JSON_FILE_OR_STRING",
        help="experiment, profile and plant metadata (a JSON object) for the sidecar",
    )
    parser.add_argument(
        "--dbc",
        type=Path,
        default=rig.DBC_PATH,
        help="CAN matrix whose hash goes into the sidecar and decodes E2E counters",
    )
    parser.add_argument(
        "--flush-interval",
        type=float,
        default=0.5,
        metavar="S",
        help="flush the file at least this often (default 0.5 s, at most 1 s)",
    )
    add_bus_arguments(parser)
    parser.set_defaults(func=run)


def load_meta(text: str | None) -> dict[str, Any]:
    """``--meta``: a JSON file or a JSON object given inline."""
    if not text:
        return {}
    candidate = Path(text)
    source = "--meta"
    if not text.lstrip().startswith("{") and candidate.is_file():
        source = str(candidate)
        try:
            text = candidate.read_text()
        except OSError as exc:
            raise ConfigError(f"{candidate}: cannot read: {exc.strerror}") from None
    try:
        meta = json.loads(text)
    except ValueError as exc:
        raise ConfigError(f"{source}: not valid JSON ({exc}) and not a readable file") from None
    if not isinstance(meta, dict):
        raise ConfigError(f"{source}: must be a JSON object")
    return meta


def _dbc_info(path: Path) -> dict[str, Any] | None:
    try:
        data = path.read_bytes()
    except OSError:
        return None
    return {"path": str(path), "sha256": hashlib.sha256(data).hexdigest()}


def run(args: argparse.Namespace) -> int:
    if args.recover is not None:
        return _recover(args.recover)
    if not 0 < args.flush_interval <= 1.0:
        raise ConfigError("--flush-interval must be in (0, 1] seconds")
    if args.file_size < 0:
        raise ConfigError("--file-size must be >= 0")
    meta = load_meta(args.meta)
    output: Path = args.output
    if not output.parent.is_dir():
        raise LogFormatError(f"{output}: directory {output.parent} does not exist")
    replaced = ReplacedLog.check(output, force=args.force)
    gaps = E2EGapCounter.for_dbc(args.dbc)
    gc.freeze()  # the loaded modules live until exit: never walk them again (pauses, slow exit)
    stop = threading.Event()
    # Held until the sidecar is written: a stop signal on the way out must not kill us.
    with handle_signals(lambda _: stop.set(), signal.SIGTERM, signal.SIGINT):
        return _record(args, meta, replaced, gaps, stop)


def _record(
    args: argparse.Namespace,
    meta: dict[str, Any],
    replaced: ReplacedLog,
    gaps: E2EGapCounter | None,
    stop: threading.Event,
) -> int:
    """Record until ``stop`` is set or the bus is lost, then write the sidecar and report."""
    output: Path = args.output
    bus_description = "?"
    started = time.time()
    recorder: Recorder | None = None

    def session(bus: can.BusABC) -> None:
        # The file is touched only now that the bus is open: a bus that cannot be reached
        # leaves an existing log as it was.
        nonlocal bus_description, recorder
        bus_description = describe_bus(bus)
        replaced.set_aside()
        recorder = Recorder(
            output,
            file_size=args.file_size,
            flush_interval=args.flush_interval,
            frame_hook=gaps.observe if gaps is not None else None,
        )
        print(
            f"rig log: ready: recording {bus_description} to {output}", file=sys.stderr, flush=True
        )
        status.report_ready(path=str(output), bus=bus_description)
        recorder.record(bus, stop)

    failure: Exception | None = None
    try:
        supervise(lambda: open_bus(args), session, reconnect=False, stop=stop)
    except (BusError, LogFormatError) as exc:
        failure = exc
    if recorder is None:  # the bus never opened, or the file could not be created
        replaced.restore()
        status.report_result(frames_recorded=0, path=str(output), gaps=None, error=str(failure))
        if failure is not None:
            raise failure
        return 0
    if not isinstance(failure, LogFormatError):
        try:
            recorder.close()
        except LogFormatError as exc:
            failure = exc
    sidecar = {
        **meta,
        "log": str(output),
        "files": recorder.files,
        "format": output.suffix.lower(),
        "bus": bus_description,
        "dbc": _dbc_info(args.dbc),
        "rig_version": rig.__version__,
        "started": started,
        "stopped": time.time(),
        "frames_recorded": recorder.frames,
        "e2e": gaps.summary() if gaps is not None else {"checked": False},
        "error": str(failure) if failure else None,
    }
    try:
        # Exclusive: --force set the old sidecar aside, and one written meanwhile is another's.
        write_sidecar(output, sidecar, exclusive=True)
    except OSError as exc:
        print(f"rig log: cannot write the sidecar of {output}: {exc.strerror}", file=sys.stderr)
        failure = failure or LogFormatError(f"{output}: cannot write its sidecar: {exc.strerror}")
    if failure is None:
        replaced.discard()
    else:
        replaced.keep()
    gap_text = (
        f", {gaps.total_gaps} E2E counter gaps"
        if gaps is not None
        else ", E2E counters not checked"
    )
    print(f"rig log: {recorder.frames} frames recorded to {output}{gap_text}", flush=True)
    status.report_result(
        frames_recorded=recorder.frames,
        path=str(output),
        files=recorder.files,
        gaps=gaps.total_gaps if gaps is not None else None,
        error=str(failure) if failure else None,
    )
    if failure is not None:
        raise failure
    return 0


def _recover(path: Path) -> int:
    """``--recover FILE``: the .mf4 from its journal, and the sidecar's frame count made true."""
    frames = recover_journal(path)
    meta = read_sidecar(path) or {"log": str(path), "files": [str(path)], "format": ".mf4"}
    meta.update(frames_recorded=frames, recovered_from_journal=True)
    write_sidecar(path, meta)
    print(f"rig log: {frames} frames recovered to {path}", flush=True)
    return 0
