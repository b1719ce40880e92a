"""``rig identify``: train the MPC and APC RNNs (and baselines) from logs, a CSV, or an offline campaign."""

from __future__ import annotations

import argparse
import logging
import os
import time
from pathlib import Path

from rig.errors import ConfigError

log = logging.getLogger("rig.identify")


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser(
        "identify",
        help="identify the MPC/APC RNN models from logs (or a CSV) by Levenberg-Marquardt",
        description=(
            "Decode the logs with the DBC, align commands and pressures on the 10 ms step grid, low-pass the "
            "pressures at 10 Hz (zero-phase), train the paper's NARX networks for MPC and APC plus ARX and "
            "Hammerstein baselines, and write models (mpc.npz, apc.npz, combined.npz, baselines/) and, with "
            "--report, metrics.json, report.md and figures. Logs are assigned to MPC or APC by their preset "
            "metadata or content (MPC: SOL at 100 %%; APC: PCSV at 10 %%); mpc-id/apc-id train, and combined-id, "
            "if given, trains the combined model's coupled part; the rest validate."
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
        help="instead of logs: run the campaign's presets offline through the plant (rig.plant.simulate)",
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
    tr = p.add_argument_group("training")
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
        help="MPC output/input delays (10 9)",
    )
    tr.add_argument(
        "--apc-delays",
        type=int,
        nargs=2,
        metavar=("NA", "NB"),
        help="APC output/input delays (9 8)",
    )
    tr.add_argument(
        "--cutoff", type=float, default=10.0, metavar="HZ", help="low-pass cut-off, 0 for none (10)"
    )
    tr.add_argument("--no-baselines", action="store_true", help="skip ARX and Hammerstein")
    tr.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def _overrides(args) -> dict:
    out = {"seed": args.seed, "mode": args.mode, "progress": not args.no_progress}
    if args.hidden:
        out["hidden"] = tuple(args.hidden)
    if args.restarts:
        out["restarts"] = args.restarts
    return out


def run(args: argparse.Namespace) -> int:
    if args.csv:
        return _run_csv(args)
    from rig.ident.dataset import read_log
    from rig.ident.pipeline import default_config, identify, save, simulate_campaign

    cutoff = args.cutoff or None
    if args.simulate:
        if args.logs:
            raise ConfigError("give either LOG files or --simulate, not both")
        records = simulate_campaign(seed=args.seed, cutoff_hz=cutoff)
    else:
        if not args.logs:
            raise ConfigError("no logs given (or use --simulate, or --csv FILE)")
        from rig.codec import Codec

        codec = Codec()
        records = [read_log(path, codec, cutoff_hz=cutoff) for path in args.logs]
    configs = {}
    for kind, delays in (("mpc", args.mpc_delays), ("apc", args.apc_delays)):
        extra = _overrides(args)
        if delays:
            extra.update(na=delays[0], nb=delays[1])
        configs[kind] = default_config(kind, **extra)
    configs["combined"] = default_config(
        "combined", **_overrides(args)
    )  # the coupled part (combined-id)
    for rec in records:
        log.info("%s: %s, %d steps (%s)", rec.name, rec.kind, rec.n, rec.source)
    t0 = time.perf_counter()
    result = identify(records, configs, baselines=not args.no_baselines)
    written = save(result, args.output)
    sec = result.seconds
    parts = [
        f"{name} ({sec[kind]:.1f} s, CPU {sec[kind + '_cpu']:.1f} s)"
        for kind, name in (("mpc", "MPC"), ("apc", "APC"), ("combined", "coupled"))
        if kind in sec
    ]
    training = sum(sec[kind] for kind in ("mpc", "apc", "combined") if kind in sec)
    print(
        f"rig identify: trained {', '.join(parts[:-1])} and {parts[-1]} RNNs: {training:.1f} s of training, "
        f"{time.perf_counter() - t0:.1f} s with baselines and evaluation (load average {os.getloadavg()[0]:.1f}); "
        f"wrote {len(written)} model files to {args.output}"
    )
    _print_summary(result.metrics)
    if args.report:
        from rig.ident.report import write_report

        path = write_report(result, args.report)
        print(f"rig identify: report {path}, metrics {args.report / 'metrics.json'}")
    return 0


def _print_summary(metrics: dict) -> None:
    print(
        f"{'data set':<11} {'model':<14} {'one-step p99':>12} {'free-run RMSE':>14} {'max':>7} {'fit %':>7}"
    )
    for name, per_model in metrics.items():
        for family, modes in per_model.items():
            one, free = modes["one_step"], modes["free_run"]
            print(
                f"{name:<11} {family:<14} {one['p99_abs']:12.3f} {free['rmse']:14.3f} {free['max_abs']:7.3f} "
                f"{free['fit_percent']:7.1f}"
            )


def _run_csv(args) -> int:
    from rig.ident import (
        TrainConfig,
        error_metrics,
        fit_arx,
        fit_hammerstein,
        save_model,
        train_narx,
    )
    from rig.ident.baselines import refit_output_error
    from rig.ident.dataset import read_csv_columns
    from rig.ident.report import write_metrics

    if args.logs or args.simulate:
        raise ConfigError("--csv trains on the CSV alone: give no LOG files and no --simulate")
    if not (args.u and args.y and args.dt):
        raise ConfigError("--csv needs --u COLS, --y COL and --dt S")
    if args.dt <= 0:
        raise ConfigError(f"--dt must be positive, got {args.dt}")
    u_cols = [c.strip() for c in args.u.split(",") if c.strip()]
    u, y = read_csv_columns(args.csv, u_cols, args.y)
    if args.cutoff and args.cutoff < 0.5 / args.dt:
        from rig.ident.filtering import lowpass

        y = lowpass(y, args.dt, args.cutoff)
    sets = {"train": (u, y)}
    if args.val_csv:
        val_u = [c.strip() for c in (args.val_u or args.u).split(",")]
        sets["val"] = read_csv_columns(args.val_csv, val_u, args.val_y or args.y)
    na, nb = args.delays
    limits = tuple(args.limits) if args.limits else None
    cfg = TrainConfig(
        na=na,
        nb=nb,
        nk=1,
        hidden=tuple(args.hidden or (3,)),
        restarts=args.restarts or 3,
        mode=args.mode,
        horizons=(50, 200, 1000),
        sim_max_iter=100,
        val_fraction=0.0,
        output_limits=limits,
        seed=args.seed,
        progress=not args.no_progress,
    )
    models = {"rnn": train_narx(u, y, cfg, dt=args.dt)}
    if not args.no_baselines:
        models["arx"] = fit_arx(u, y, na, nb, 1, args.dt, output_limits=limits)
        models["hammerstein"] = fit_hammerstein(u, y, na, nb, 1, args.dt, output_limits=limits)
        for family in ("arx", "hammerstein"):
            models[f"{family}_oe"] = refit_output_error(models[family], u, y)
    metrics = {}
    for name, (su, sy) in sets.items():
        metrics[name] = {}
        for family, model in models.items():
            metrics[name][family] = {
                "one_step": error_metrics(sy, model.predict(su, sy), model.n0),
                "free_run": error_metrics(sy, model.simulate(su, sy), model.n0),
            }
    out = Path(args.output)
    for family, model in models.items():
        model.meta["metrics"] = {name: metrics[name][family] for name in metrics}
        save_model(model, out / ("model.npz" if family == "rnn" else f"{family}.npz"))
    write_metrics(metrics, (args.report or out) / "metrics.json")
    _print_summary(metrics)
    return 0
