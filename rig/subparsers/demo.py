"""``rig demo``: the main job, end to end on the rig (the README's first command)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rig.demo import DemoResult


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    from rig.bus import add_bus_arguments
    from rig.vocab import CLOCKS, Clock

    parser = subparsers.add_parser(
        "demo",
        help="the main job: bus, TCU, experiments, logs, identification, live observer, report",
        description=(
            "Use the configured bus, else bring up a private one (a loopback hub of its own, or a "
            "vcan where SocketCAN allows) and take it down at the end; record the three "
            "identification experiments through the emulated TCU, identify the MPC, APC and "
            "combined RNNs and the baselines from the logs, start the observer with them, run the "
            "five validation experiments with the observer live, and write OUT/report.md, "
            "OUT/metrics.json and the figures. Leaves no process behind."
        ),
    )
    parser.add_argument(
        "-o",
        "--output",
        type=Path,
        default=Path("out"),
        metavar="DIR",
        help="output directory (default: %(default)s)",
    )
    parser.add_argument(
        "--clock",
        choices=CLOCKS,
        default=str(Clock.LOCKSTEP),
        help="lockstep: as fast as the bus allows, deterministic (default); realtime: true time",
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help="smoke run: short experiments and one small network per model",
    )
    parser.add_argument(
        "--seed", type=int, default=0, metavar="N", help="noise and training seed (default: 0)"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_bus_arguments(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rig.campaign import bus_args_from_namespace, sigterm_as_interrupt
    from rig.demo import DemoConfig, run_demo
    from rig.status import report_ready, report_result
    from rig.vocab import Clock

    config = DemoConfig(
        out_dir=args.output,
        clock=Clock(args.clock),
        quick=args.quick,
        bus_args=bus_args_from_namespace(args),
        seed=args.seed,
        progress=False if args.no_progress else None,
    )
    with sigterm_as_interrupt():
        result = run_demo(config, ready=lambda fields: report_ready(**fields))
    report_result(report=str(result.report), experiments=len(result.experiments))
    print_summary(result)
    return 0


def print_summary(result: DemoResult) -> None:
    """The final table: the paper's figure beside ours, per data set."""
    from rig.ident.report import PAPER

    if result.identified is None:
        raise ValueError("print_summary needs the identification's result")
    metrics = result.identified.metrics
    live = {run.name: run.metrics() for run in result.live}
    print(f"bus: {result.bus}; clock: {result.clock}; report: {result.report}")
    width = max(len("data set"), *(len(name) for name in metrics))
    header = (
        f"{'data set':<{width}} {'paper (one-step)':<21} {'1-step p99':>10} {'free fit%':>9} "
        f"{'free max':>8} {'ARX rmse':>8} {'Ham rmse':>8} {'RNN rmse':>8} {'live p99':>8}"
    )
    print(header)
    for name, per_model in metrics.items():
        one, free = per_model["rnn"].one_step, per_model["rnn"].free_run
        live_one = live.get(name, {}).get("one_step")
        print(
            f"{name:<{width}} {PAPER.get(name, (None, None, '-'))[2]:<21} {one.p99_abs:>10.3f} "
            f"{free.fit_percent:>9.1f} {free.max_abs:>8.3f} "
            f"{per_model['arx'].one_step.rmse:>8.3f} "
            f"{per_model['hammerstein'].one_step.rmse:>8.3f} {one.rmse:>8.3f} "
            f"{live_one['p99_abs'] if live_one else float('nan'):>8.3f}"
        )
    total = sum(result.stage_seconds.values())
    print(f"{len(result.experiments)} experiments, {total:.0f} s in all")
