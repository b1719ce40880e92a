"""``rig fleet``: Monte-Carlo over plant units x oil temperatures x experiments (Dask)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

log = logging.getLogger("rig.fleet")


def _workers(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of workers") from None
    if value < 0:
        raise argparse.ArgumentTypeError("workers must be >= 0 (0: serially in this process)")
    return value


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "fleet",
        help="Monte-Carlo over plant units x oil temperatures: evaluate models, identify units",
        description=(
            "Draw the units of FLEET.toml (docs/fleet.md), run each unit x oil temperature as one "
            "task on the offline plant (no bus) and write one row per unit x temperature x "
            "experiment x model to DIR/results.parquet, with DIR/report.md. evaluate scores the "
            "given models (default: the shipped ones); identify identifies every unit from "
            "scratch and scores it on its own experiments. Tasks run on an embedded Dask "
            "cluster on 127.0.0.1, or on an existing one with --scheduler."
        ),
    )
    parser.add_argument("fleet", metavar="FLEET.toml", help="fleet description")
    parser.add_argument("-o", "--output", required=True, metavar="DIR", help="run directory")
    parser.add_argument(
        "--task", choices=("evaluate", "identify"), default="evaluate", help="default: evaluate"
    )
    parser.add_argument(
        "--workers",
        type=_workers,
        metavar="N",
        help="embedded cluster: N worker processes (default: one per core; 0: serially here)",
    )
    parser.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run on this existing Dask scheduler (e.g. tcp://host:8786) instead",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in DIR: tasks already finished there are not repeated",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rig.fleet.run import run_fleet
    from rig.fleet.spec import read_fleet

    spec = read_fleet(args.fleet)
    result = run_fleet(
        spec,
        Path(args.output),
        kind=args.task,
        workers=args.workers,
        scheduler=args.scheduler,
        resume=args.resume,
    )
    print(
        f"{result.tasks} tasks ({result.skipped} already done, {result.stats.ran} run in "
        f"{result.stats.seconds:.1f} s): {result.out_dir / 'results.parquet'}, {result.report}"
    )
    return 0
