"""``rig identify``: train the MPC and APC RNNs (and baselines) from logs, a CSV, or an offline
campaign.

The command parses its arguments and reports; training, evaluation and saving are
:mod:`rig.ident.pipeline`'s, for logs and for a plain CSV alike.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from rig.errors import ConfigError
from rig.ident.recipe import (
    ACCEPT_FIT_PERCENT,
    DEFAULT_OIL_TEMP_C,
    DEFAULT_RECIPE,
    MODEL_CLASSES,
    PAPER_DELAYS,
    RECIPES,
)

if TYPE_CHECKING:
    from rig.ident.train import TrainConfig
from rig.vocab import ModelKind

log = logging.getLogger("rig.identify")


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser(
        "identify",
        help="identify the MPC/APC RNN models from logs (or a CSV) by Levenberg-Marquardt",
        description=(
            "Needs at least an MPC log and an APC log: the presets mpc-id and apc-id make them "
            "(rig excite mpc-id / apc-id while rig log records, or rig campaign for all eleven "
            "presets); the default robust recipe also needs aprbs-mpc-id, aprbs-apc-id (and "
            "aprbs-id beside combined-id for the coupled part); --simulate makes the eleven "
            "offline instead. "
            "Decodes the logs with the DBC, aligns commands and pressures on the 10 ms step grid, "
            "low-passes the pressures at 10 Hz (zero-phase), trains the paper's NARX networks for "
            "MPC and APC plus ARX and Hammerstein baselines, and writes models (mpc.npz, apc.npz, "
            "combined.npz, baselines/) and, with --report, metrics.json, report.md and figures. "
            "Logs are assigned to MPC or APC by their preset metadata or content (MPC: SOL held at "
            "100 %; APC: PCSV held at 10 %); mpc-id/apc-id train, combined-id, if given, trains "
            "the combined model's coupled part, and the rest validate."
        ),
    )
    p.add_argument(
        "logs", nargs="*", type=Path, metavar="LOG", help="logs (.log .asc .blf .csv .mf4, candump)"
    )
    p.add_argument(
        "-o",
        "--output",
        type=Path,
        required=True,
        metavar="MODELS_DIR",
        help="directory for the models",
    )
    p.add_argument(
        "--report", type=Path, metavar="DIR", help="write metrics.json, report.md and figures here"
    )
    p.add_argument(
        "--simulate",
        action="store_true",
        help="instead of logs: run the campaign's eleven presets offline through the plant "
        "(rig.plant.simulate)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="training seed; with --simulate also the plant noise seed",
    )
    src = p.add_argument_group("plain CSV (public benchmarks)")
    src.add_argument(
        "--csv", type=Path, metavar="FILE", help="train one NARX on columns of this CSV"
    )
    src.add_argument("--u", metavar="COLS", help="comma-separated input columns")
    src.add_argument("--y", metavar="COL", help="output column")
    src.add_argument("--dt", type=float, metavar="S", help="sample time of the CSV rows (s)")
    src.add_argument(
        "--val-csv", type=Path, metavar="FILE", help="validation CSV with the same columns"
    )
    src.add_argument("--val-u", metavar="COLS", help="validation input columns (default: --u)")
    src.add_argument("--val-y", metavar="COL", help="validation output column (default: --y)")
    src.add_argument(
        "--delays",
        type=int,
        nargs=2,
        metavar=("NA", "NB"),
        default=(2, 2),
        help="CSV model: output and input delays (default 2 2)",
    )
    src.add_argument(
        "--limits", type=float, nargs=2, metavar=("LO", "HI"), help="CSV model: sensor range of y"
    )
    p.add_argument(
        "--oil-temp",
        type=float,
        action="append",
        metavar="C",
        help="with --simulate: the oil temperature of the campaign (default 40); given several "
        "times, one model set per temperature into MODELS_DIR/oil<C>C/, which the observer "
        "schedules by the TCU_Status oil temperature",
    )
    p.add_argument(
        "--plant-params",
        type=Path,
        metavar="TOML",
        help="with --simulate: the unit's plant parameters (see rig/plant/default_params.toml)",
    )
    tr = p.add_argument_group("training")
    tr.add_argument(
        "--recipe",
        choices=RECIPES,
        default=DEFAULT_RECIPE,
        help=f"robust: trains on the paper's sets and the APRBS envelope sets, short one-step "
        f"stage, restarts until 90 %% held-out free-run fit (the coupled part: until one settles), "
        f"one steady state per held input; "
        f"paper: the paper's sets and the recipe its reproduction was tuned with on the "
        f"default unit at 40 C, the shipped models' (default: {DEFAULT_RECIPE}; "
        f"docs/benchmarks.md)",
    )
    tr.add_argument(
        "--model-class",
        choices=MODEL_CLASSES,
        default=MODEL_CLASSES[0],
        help="narx: the paper's input-output RNN (default); ss: a neural state-space model "
        "(an encoder for the initial state, a state network, a linear output), trained on "
        "simulation error by the same LM engine (docs/benchmarks.md, 'Neural state-space models')",
    )
    tr.add_argument(
        "--mode",
        choices=("simulation", "one_step"),
        default="simulation",
        help="simulation: one-step LM then LM on free-run windows (default); one_step: the paper's",
    )
    tr.add_argument(
        "--hidden",
        type=int,
        nargs="+",
        metavar="H",
        help="hidden sizes to choose from on validation",
    )
    tr.add_argument("--restarts", type=int, metavar="N", help="random restarts per hidden size")
    tr.add_argument(
        "--mpc-delays",
        type=int,
        nargs=2,
        metavar=("NA", "NB"),
        help="MPC output/input delays ({} {})".format(*PAPER_DELAYS[ModelKind.MPC]),
    )
    tr.add_argument(
        "--apc-delays",
        type=int,
        nargs=2,
        metavar=("NA", "NB"),
        help="APC output/input delays ({} {})".format(*PAPER_DELAYS[ModelKind.APC]),
    )
    tr.add_argument(
        "--cutoff", type=float, default=10.0, metavar="HZ", help="low-pass cut-off, 0 for none (10)"
    )
    tr.add_argument("--no-baselines", action="store_true", help="skip ARX and Hammerstein")
    tr.add_argument(
        "--keep-rejects",
        action="store_true",
        help="when an RNN fails an acceptance check (its free run settles at held inputs; its "
        f"free-run fit on the held-out part of its training record reaches "
        f"{ACCEPT_FIT_PERCENT:g} %%), still write "
        "the models, marked rejected in their header (the exit status stays 1); without it "
        "nothing is written into MODELS_DIR",
    )
    tr.add_argument(
        "--no-progress",
        action="store_true",
        help="no progress bars (shown only when stderr is a terminal)",
    )
    p.set_defaults(func=run)


def _overrides(args) -> dict:
    out = {
        "seed": args.seed,
        "mode": args.mode,
        "progress": not args.no_progress,
        "model_class": args.model_class,
    }
    if args.hidden:
        out["hidden"] = tuple(args.hidden)
    if args.restarts:
        out["restarts"] = args.restarts
    return out


def run(args: argparse.Namespace) -> int:
    if args.csv:
        return _run_csv(args)
    from rig.ident.dataset import read_log
    from rig.ident.pipeline import simulate_campaign

    cutoff = args.cutoff or None
    temps = args.oil_temp or [DEFAULT_OIL_TEMP_C]
    if args.simulate:
        if args.logs:
            raise ConfigError("give either LOG files or --simulate, not both")
        from rig.plant import load_params

        params = load_params(args.plant_params) if args.plant_params else None
        if len(temps) > 1:
            from rig.observer.models import band_dir_name

            if len(set(temps)) < len(temps):
                raise ConfigError(f"--oil-temp given twice: {', '.join(f'{t:g}' for t in temps)}")
            trained = []
            for temp in temps:  # every band passes the gate before anything is written
                print(f"rig identify: oil {temp:g} C", flush=True)
                records = simulate_campaign(
                    seed=args.seed, cutoff_hz=cutoff, params=params, oil_temp_c=temp
                )
                band = band_dir_name(temp)
                trained.append((band, _train(args, records, args.report and args.report / band)))
            for band, (result, t0) in trained:
                _write(args, result, t0, args.output / band, args.report and args.report / band)
            return 0
        records = simulate_campaign(
            seed=args.seed, cutoff_hz=cutoff, params=params, oil_temp_c=temps[0]
        )
    else:
        if args.oil_temp or args.plant_params:
            raise ConfigError(
                "--oil-temp and --plant-params go with --simulate (a log carries its own)"
            )
        if not args.logs:
            raise ConfigError("no logs given (or use --simulate, or --csv FILE)")
        from rig.codec import Codec

        codec = Codec()
        records = [read_log(path, codec, cutoff_hz=cutoff) for path in args.logs]
    result, t0 = _train(args, records, args.report)
    return _write(args, result, t0, args.output, args.report)


def _train(args, records, report: Path | None):
    """Train on ``records`` and gate: ``(result, start time)``, or the gate's error."""
    from rig.ident.pipeline import default_config, gate_error, identify

    configs: dict[str, TrainConfig] = {}
    for kind, delays in ((ModelKind.MPC, args.mpc_delays), (ModelKind.APC, args.apc_delays)):
        extra = _overrides(args)
        if delays:
            extra.update(na=delays[0], nb=delays[1])
        configs[kind] = default_config(kind, recipe=args.recipe, **extra)
    # the coupled part, trained when combined-id is among the logs
    configs[ModelKind.COMBINED] = default_config(
        ModelKind.COMBINED, recipe=args.recipe, **_overrides(args)
    )
    for rec in records:
        log.info("%s: %s, %d steps (%s)", rec.name, rec.kind, rec.n, rec.source)
    t0 = time.perf_counter()
    result = identify(records, configs, baselines=not args.no_baselines)
    if result.rejected and not args.keep_rejects:
        _print_summary(result.metrics)
        _report(result, report)
        raise gate_error(result.rejected, kept=False)
    return result, t0


def _write(args, result, t0: float, output: Path, report: Path | None) -> int:
    """Write the models into ``output`` and report; 0, or the gate's error for kept rejects."""
    from rig.ident.pipeline import gate_error, save

    written = save(result, output, keep_rejects=args.keep_rejects)
    sec = result.seconds
    parts = [
        f"{name} ({sec[kind]:.1f} s, CPU {sec[f'{kind}_cpu']:.1f} s)"
        for kind, name in (
            (ModelKind.MPC, "MPC"),
            (ModelKind.APC, "APC"),
            (ModelKind.COMBINED, "coupled"),
        )
        if kind in sec
    ]
    training = sum(sec[kind] for kind in ModelKind if kind in sec)
    print(
        f"rig identify: trained {', '.join(parts[:-1])} and {parts[-1]} RNNs: "
        f"{training:.1f} s of training, {time.perf_counter() - t0:.1f} s with baselines and "
        f"evaluation (load average {os.getloadavg()[0]:.1f}); "
        f"wrote {len(written)} model files to {output}"
    )
    _print_summary(result.metrics)
    _report(result, report)
    if result.rejected:
        raise gate_error(result.rejected, kept=True)
    if report:
        _suite(output, report, result.records)
    return 0


def _suite(models_dir: Path, report_dir: Path, records) -> None:
    """The generalization suite on the models just written, appended to the report."""
    from rig.suite import suite_report

    section = suite_report(models_dir, report_dir, records=records)
    with open(report_dir / "report.md", "a", encoding="utf-8") as handle:
        handle.write("\n" + section + "\n")
    print(f"rig identify: generalization suite in {report_dir / 'suite'} and the report")


def _report(result, report_dir: Path | None) -> None:
    if report_dir:
        from rig.ident.report import write_report

        path = write_report(result, report_dir)
        print(f"rig identify: report {path}, metrics {report_dir / 'metrics.json'}")


def _print_summary(metrics) -> None:
    print(
        f"{'data set':<11} {'model':<14} {'one-step p99':>12} {'free-run RMSE':>14} {'max':>7} "
        f"{'fit %':>7}"
    )
    for name, per_model in metrics.items():
        for family, ev in per_model.items():
            one, free = ev.one_step, ev.free_run
            print(
                f"{name:<11} {family:<14} {one.p99_abs:12.3f} {free.rmse:14.3f} "
                f"{free.max_abs:7.3f} {free.fit_percent:7.1f}"
            )


def _columns(flag: str, text: str) -> list[str]:
    cols = [c.strip() for c in text.split(",") if c.strip()]
    if not cols:
        raise ConfigError(f"{flag} names no column, got {text!r}")
    return cols


def _read_table(path: Path, u_cols: list[str], y_col: str) -> tuple[np.ndarray, np.ndarray]:
    """The columns of a CSV, every value finite (a clear error naming the column otherwise)."""
    from rig.ident.dataset import read_csv_columns

    u, y = read_csv_columns(path, u_cols, y_col)
    for name, column in [*zip(u_cols, u.T, strict=True), (y_col, y)]:
        bad = np.flatnonzero(~np.isfinite(column))
        if bad.size:
            more = f" and {bad.size - 1} more" if bad.size > 1 else ""
            raise ConfigError(
                f"{path}: column {name!r} is not finite ({column[bad[0]]}) in data row "
                f"{bad[0] + 1}{more}"
            )
    return u, y


def _run_csv(args) -> int:
    from rig.ident.persistence import save_table_models
    from rig.ident.pipeline import gate_error, identify_table
    from rig.ident.recipe import table_config
    from rig.ident.report import write_metrics

    if args.logs or args.simulate:
        raise ConfigError("--csv trains on the CSV alone: give no LOG files and no --simulate")
    if not (args.u and args.y and args.dt is not None):
        raise ConfigError("--csv needs --u COLS, --y COL and --dt S")
    if not math.isfinite(args.dt) or args.dt <= 0:
        raise ConfigError(f"--dt must be a positive number of seconds, got {args.dt}")
    u_cols = _columns("--u", args.u)
    u, y = _read_table(args.csv, u_cols, args.y)
    if args.cutoff and args.cutoff < 0.5 / args.dt:
        from rig.ident.filtering import lowpass

        y = lowpass(y, args.dt, args.cutoff)
    sets = {"train": (u, y)}
    if args.val_csv:
        val_u = _columns("--val-u" if args.val_u else "--u", args.val_u or args.u)
        sets["val"] = _read_table(args.val_csv, val_u, args.val_y or args.y)
    na, nb = args.delays
    cfg = table_config(
        na,
        nb,
        hidden=tuple(args.hidden) if args.hidden else None,
        restarts=args.restarts,
        mode=args.mode,
        model_class=args.model_class,
        output_limits=tuple(args.limits) if args.limits else None,
        seed=args.seed,
        progress=not args.no_progress,
    )
    result = identify_table(sets, cfg, args.dt, baselines=not args.no_baselines)
    _print_summary(result.metrics)
    rejected = {"rnn": result.rejected} if result.rejected else {}
    if rejected and not args.keep_rejects:
        if args.report:
            write_metrics(result.metrics, args.report / "metrics.json")
        raise gate_error(rejected, kept=False)
    save_table_models(
        result.models, result.metrics, args.output, result.rejected, keep_rejects=args.keep_rejects
    )
    write_metrics(result.metrics, (args.report or args.output) / "metrics.json")
    if rejected:
        raise gate_error(rejected, kept=True)
    return 0
