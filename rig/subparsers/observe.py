"""``rig observe``: the live pressure observer on the bus, or offline over a recorded log."""

from __future__ import annotations

import argparse
import logging
import signal
from pathlib import Path

import rig

log = logging.getLogger("rig.observer")


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    from rig.bus import add_bus_arguments

    parser = subparsers.add_parser(
        "observe",
        help="run the pressure observer live on the bus, or offline over a log (--log)",
        description=(
            "Live: for every TCU_Pressure publish OBS_Pressure (one-step prediction, free-run "
            "estimate, residual, validity) and OBS_Status every second; SIGHUP reloads the models, "
            "SIGTERM stops. Offline (--log): run the same observer over a recorded log as fast as "
            "possible and write metrics.json and plots to --report DIR."
        ),
    )
    add_bus_arguments(parser)
    parser.add_argument(
        "--models",
        type=Path,
        default=rig.MODELS_DIR,
        metavar="DIR",
        help=f"directory of the identified models (default {rig.MODELS_DIR})",
    )
    parser.add_argument(
        "--log",
        type=Path,
        default=None,
        metavar="FILE",
        help="offline: observe this recorded log instead of the bus",
    )
    parser.add_argument(
        "--report",
        type=Path,
        default=None,
        metavar="DIR",
        help="offline: write DIR/metrics.json and plots (needs --log)",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rig.errors import ConfigError

    if args.report is not None and args.log is None:
        raise ConfigError("--report needs --log FILE (the live observer reports on the bus)")
    if args.log is not None:
        return run_offline(args)
    return run_live(args)


def run_offline(args: argparse.Namespace) -> int:
    from rig.observer import load_observer_model, observe_log, write_report

    model = load_observer_model(args.models)
    result = observe_log(args.log, model)
    log.info("%s: %s", args.log, result.stats.summary())
    log.info(
        "%d frames in %.3f s (%.0f frames/s)",
        result.frames,
        result.seconds,
        result.frames_per_second,
    )
    metrics = result.metrics()
    for mode, values in metrics.items():
        log.info(
            "%s: rmse %.4f bar, p99 %.4f bar, max %.4f bar, fit %.1f %%",
            mode,
            values["rmse"],
            values["p99_abs"],
            values["max_abs"],
            values["fit_percent"],
        )
    if args.report is not None:
        path = write_report(result, args.report)
        log.info("wrote %s", path)
    return 0


def run_live(args: argparse.Namespace) -> int:
    from rig.bus import open_bus
    from rig.observer import ObserverDaemon, load_observer_model

    # The handlers are in place before the models load (seconds, more with a cold numba
    # cache): a signal meanwhile is remembered, never the default action that kills us.
    pending: list[int] = []
    daemon: ObserverDaemon | None = None

    def on_signal(signum: int, frame: object) -> None:
        if daemon is None:
            pending.append(signum)
        elif signum == signal.SIGHUP:
            daemon.request_reload()
        else:
            daemon.stop()

    previous = {
        sig: signal.signal(sig, on_signal) for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)
    }
    try:
        daemon = ObserverDaemon(lambda: open_bus(args), load_observer_model, args.models)
        if any(sig != signal.SIGHUP for sig in pending):
            return 0  # asked to stop while loading
        if pending:
            daemon.request_reload()  # the files may have changed while they loaded
        daemon.run()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0
