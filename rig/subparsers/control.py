"""``rig control``: closed-loop clutch-pressure control of the TCU over the bus."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import rig
from rig.bus import add_bus_arguments
from rig.control import FEEDBACKS
from rig.control.controllers import CONTROLLERS, describe_controllers
from rig.control.reference import PRESETS, TYPES
from rig.subparsers._lockstep import add_lockstep_arguments, check_lockstep_arguments
from rig.vocab import CLOCKS, Clock

log = logging.getLogger("rig.control")


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "control",
        help="close the loop: make the TCU's clutch pressure track a request (PI or MPC)",
        description=(
            "Every 10 ms step: send HIL_DutyCmd, read TCU_Pressure, and compute the next SOL duty "
            "so that P_Eff tracks REFERENCE (bar); PCSV follows the line-pressure rule. lockstep: "
            "one step per TCU answer (rig tcu --clock lockstep); realtime: a drift-free 10 ms "
            "schedule. "
            "Without valid feedback for 50 ms it commands the safe duty (SOL 0 %, PCSV 10 %). "
            "Prints the run's metrics; -o writes them with the per-step data."
        ),
    )
    parser.add_argument(
        "reference",
        metavar="REFERENCE",
        help=f"reference type ({', '.join(TYPES)}) or shift preset ({', '.join(PRESETS)})",
    )
    group = parser.add_argument_group("reference options (bar, s)")
    group.add_argument("--duration", type=float, metavar="S", help="length (presets: pad/repeat)")
    group.add_argument(
        "--level", type=float, metavar="BAR", help="const: the level; presets: the target"
    )
    group.add_argument("--low", type=float, default=-1.5, metavar="BAR", help="step/ramp: low end")
    group.add_argument("--high", type=float, default=4.0, metavar="BAR", help="step/ramp: high end")
    group.add_argument("--levels", type=int, default=3, metavar="N", help="step: levels")
    group.add_argument(
        "--period", type=float, default=1.0, metavar="S", help="step: hold per level"
    )
    group.add_argument("--cycles", type=float, default=1.0, metavar="N", help="ramp: triangles")
    group.add_argument("--file", metavar="CSV", help="csv: file with columns t,p_ref")
    parser.add_argument(
        "--controller",
        choices=sorted(CONTROLLERS),
        default="mpc",
        help=f"{describe_controllers()} (default: %(default)s)",
    )
    parser.add_argument(
        "--feedback",
        choices=FEEDBACKS,
        default="sensor",
        help="sensor: TCU_Pressure.P_Eff; observer: sensorless, the model's own free run on the "
        "commanded duties (default: %(default)s)",
    )
    parser.add_argument(
        "--models",
        type=Path,
        default=rig.MODELS_DIR,
        metavar="DIR",
        help=f"identified models (default {rig.MODELS_DIR})",
    )
    parser.add_argument("--clock", choices=CLOCKS, default=Clock.LOCKSTEP.value)
    # a closed loop has a window of one command: command k + 1 depends on answer k
    add_lockstep_arguments(parser, window=False)
    parser.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        metavar="N",
        help="realtime: run under SCHED_FIFO at priority N (needs CAP_SYS_NICE)",
    )
    parser.add_argument("-o", "--output", type=Path, metavar="RUN.json|RUN.csv", help="result file")
    parser.add_argument("--plot", type=Path, metavar="FILE.png", help="figure of the run")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_bus_arguments(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import time

    from rig.bus import describe_bus, open_bus
    from rig.campaign import sigterm_as_interrupt
    from rig.control.controllers import make_controller
    from rig.control.loop import ControlLoop
    from rig.control.metrics import run_metrics
    from rig.control.model import ControlModel
    from rig.control.output import check_output, run_meta, write_run
    from rig.control.reference import build_reference
    from rig.status import report_ready, report_result
    from rig.tcu.clock import use_realtime_priority

    check_lockstep_arguments(args)
    if args.output is not None:
        check_output(args.output)
    reference = build_reference(
        args.reference,
        duration=args.duration,
        level=args.level,
        low=args.low,
        high=args.high,
        levels=args.levels,
        period=args.period,
        cycles=args.cycles,
        file=args.file,
    )
    model = ControlModel.load(args.models)
    controller = make_controller(args.controller, model)
    if args.rt_priority:
        problem = use_realtime_priority(args.rt_priority)
        if problem is not None:
            log.warning("%s; running with normal scheduling", problem)
    started = time.time()
    with sigterm_as_interrupt(), open_bus(args) as bus:
        where = describe_bus(bus)
        print(
            f"rig control: ready: {reference.name}, {len(reference)} steps, {args.controller} with "
            f"{args.feedback} feedback on {where}, clock {args.clock}",
            file=sys.stderr,
            flush=True,
        )
        report_ready(bus=where, reference=reference.name, controller=args.controller)
        loop = ControlLoop(bus, model)
        result = loop.run(
            reference,
            controller,
            feedback=args.feedback,
            clock=Clock(args.clock),
            timeout_s=args.timeout,
            progress=False if args.no_progress else None,
        )
    metrics = run_metrics(result)
    if args.output is not None:
        write_run(args.output, result, metrics, run_meta(where, args.models, started))
    if args.plot is not None:
        from rig.control.plot import plot_runs

        plot_runs([result], args.plot)
    report_result(**metrics, aborted=result.aborted)
    print(
        f"rig control: {reference.name}: RMSE {metrics['rmse_bar']} bar, max error "
        f"{metrics['max_error_bar']} bar, fill overshoot {metrics['fill_overshoot_bar']} bar, "
        f"compute p99 {metrics['compute_ms_p99']} ms, {metrics['missed_deadlines']} missed "
        f"deadlines, {metrics['failsafe_steps']} failsafe steps"
        + (f"; stopped early: {result.aborted}" if result.aborted else ""),
        file=sys.stderr,
    )
    return 0 if result.aborted is None else 1
