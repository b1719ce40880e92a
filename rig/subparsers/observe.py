"""``rig observe``: the live pressure observer on the bus, or offline over a recorded log, and
``--calibrate``: the detector's calibration from healthy logs, into the models directory."""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from pathlib import Path

import rig
from rig.campaign import handle_signals

log = logging.getLogger("rig.observer")
#: ``rig observe --log`` logs at most this many alarms, one line each.
ALARMS_LOGGED = 20


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    from rig.bus import add_bus_arguments

    parser = subparsers.add_parser(
        "observe",
        help="run the pressure observer live on the bus, or offline over a log (--log)",
        description=(
            "Live: for every TCU_Pressure publish OBS_Pressure (one-step prediction, free-run "
            "estimate, residual, validity), with a detector calibration (DIR/diagnosis.npz) "
            "OBS_Fault too, and OBS_Status every second; SIGHUP reloads the models and the "
            "calibration, SIGTERM stops. Offline (--log): run the same observer (and detector) "
            "over a recorded log as fast as possible and write metrics.json, diagnosis.json "
            "and plots to --report DIR. --calibrate LOG...: fit the detector on healthy logs "
            "and write DIR/diagnosis.npz (docs/faults.md)."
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
    parser.add_argument(
        "--calibrate",
        type=Path,
        nargs="+",
        default=None,
        metavar="LOG",
        help="fit the detector's thresholds on these healthy logs (their sidecars must list "
        "no fault) and write them to the --models directory as diagnosis.npz",
    )
    parser.add_argument(
        "--force",
        action="store_true",
        help="with --calibrate: replace an existing diagnosis.npz",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rig.errors import ConfigError

    if args.report is not None and args.log is None:
        raise ConfigError("--report needs --log FILE (the live observer reports on the bus)")
    if args.force and args.calibrate is None:
        raise ConfigError("--force needs --calibrate LOG...")
    if args.calibrate is not None:
        if args.log is not None:
            raise ConfigError("--calibrate and --log are two runs: give one of them")
        return run_calibrate(args)
    if args.log is not None:
        return run_offline(args)
    return run_live(args)


def run_calibrate(args: argparse.Namespace) -> int:
    from rig.diagnosis.calfile import CALIBRATION_FILE
    from rig.diagnosis.evaluate import calibrate_frames
    from rig.errors import ConfigError
    from rig.logio import read_frames, read_sidecar
    from rig.observer.models import load_observer

    if not args.models.is_dir():
        raise ConfigError(f"{args.models}: --calibrate needs a models directory")
    target = args.models / CALIBRATION_FILE
    if (target.exists() or target.is_symlink()) and not args.force:
        raise ConfigError(f"{target}: exists (--force replaces it)")
    for path in args.calibrate:
        if read_sidecar(path).get("faults"):
            raise ConfigError(f"{path}: its sidecar lists faults; calibrate on healthy logs only")
    loaded = load_observer(args.models, calibration=False)  # the old one is being replaced
    calibration = calibrate_frames(
        ((str(path), list(read_frames(path))) for path in args.calibrate),
        loaded.model,
        model_sha256=loaded.fingerprint,
    )
    calibration.save(target)
    log.info(
        "%s: %s over %.3f h of healthy traffic (stated false-alarm rate %.3g per hour)",
        target,
        calibration.threshold_text(),
        calibration.training_hours,
        calibration.target_per_hour,
    )
    return 0


def run_offline(args: argparse.Namespace) -> int:
    from rig.observer import load_observer, observe_log, write_report

    loaded = load_observer(args.models)
    result = observe_log(args.log, loaded.model, calibration=loaded.calibration)
    if loaded.calibration is None:  # said once the log is read: a bad log is its one error
        log.warning("no detector calibration in %s: ran without diagnosis", args.models)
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
    if loaded.calibration is not None:
        records = result.alarm_records()
        log.info("diagnosis: %d alarm(s)", len(records))
        for record in records[:ALARMS_LOGGED]:
            log.info(
                "alarm at Step_Tick %d: %s fault (confidence %.2f, onset at Step_Tick %d)",
                record["step_tick"],
                record["class"],
                record["confidence"],
                record["onset_tick"],
            )
        if len(records) > ALARMS_LOGGED:
            log.info(
                "... and %d more (all in --report DIR/diagnosis.json)", len(records) - ALARMS_LOGGED
            )
    if args.report is not None:
        path = write_report(result, args.report)
        log.info("wrote %s", path)
    return 0


def run_live(args: argparse.Namespace) -> int:
    from rig.bus import open_bus
    from rig.observer import ObserverDaemon, load_observer

    # The handlers are in place before the models load (seconds, more with a cold numba
    # cache): a signal meanwhile is remembered, never the default action that kills us.
    pending: list[int] = []
    daemon: ObserverDaemon | None = None
    loaded = threading.Lock()  # the signal watcher thread against the hand-over below

    def on_signal(signum: int) -> None:
        with loaded:
            if daemon is None:
                pending.append(signum)
                return
        if signum == signal.SIGHUP:
            daemon.request_reload()
        else:
            daemon.stop()

    with handle_signals(on_signal, signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        built = ObserverDaemon(lambda: open_bus(args), load_observer, args.models)
        with loaded:
            daemon = built
            asked = list(pending)
        if any(sig != signal.SIGHUP for sig in asked):
            return 0  # asked to stop while loading
        if asked:
            built.request_reload()  # the files may have changed while they loaded
        built.run()
    return 0
