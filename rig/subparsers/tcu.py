"""``rig tcu``: the emulated TCU as a process on the bus."""

from __future__ import annotations

import argparse
import dataclasses
import gc
import logging
import math
import signal
import sys
from typing import Any

from rig.bus import add_bus_arguments
from rig.campaign import handle_signals
from rig.errors import ConfigError
from rig.vocab import CLOCKS, Clock

log = logging.getLogger("rig.tcu")


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "tcu",
        help="run the emulated TCU (plant + E2E checks + failsafe) on the bus",
        description=(
            "Receive HIL_DutyCmd, run the plant and send TCU_Pressure every 10 ms step and "
            "TCU_Status + TCU_CmdStats every 100 ms. Commands with a bad CRC, wrong DLC, "
            "out-of-range duty, repeated counter, a counter jump beyond the DBC's "
            "E2E_MaxDeltaCounter or a Cmd_Tick already answered are rejected and counted by "
            "reason; a skipped counter within it is counted in Rej_Counter but the command is "
            "applied (it is "
            "authentic and the newest). After a command timeout counter and tick re-synchronise. "
            "Pressures beyond the transducer's span (the signal range) are clamped, counted and "
            "flagged in TCU_Status.Sensor_Clamped. Prints a ready line on stdout when listening "
            "and a "
            "summary on stderr at exit. SIGTERM/SIGINT stop it cleanly; a lost bus ends it with "
            "exit code 3."
        ),
    )
    add_bus_arguments(parser)
    parser.add_argument(
        "--clock",
        choices=CLOCKS,
        default=Clock.REALTIME.value,
        help="realtime: a 10 ms schedule on the monotonic clock; lockstep: one step per valid "
        "command, answered at once (default: %(default)s)",
    )
    parser.add_argument(
        "--plant-params", metavar="FILE", help="plant parameter file (TOML); default: shipped"
    )
    parser.add_argument(
        "--oil-temp", type=float, default=40.0, metavar="C", help="oil temperature (default: 40)"
    )
    parser.add_argument(
        "--seed", type=int, default=None, metavar="N", help="seed of the sensor noise"
    )
    parser.add_argument("--no-noise", action="store_true", help="noise-free plant")
    parser.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="SPEC",
        help="inject a fault, KIND[:onset=S,magnitude=M,ramp=S,duration=S] (repeatable), e.g. "
        "leak:onset=5,magnitude=2,ramp=1; onset in plant time from start. Kinds, units and "
        "significant magnitudes: docs/faults.md. Faults can also be sent at run time (rig fault)",
    )
    parser.add_argument(
        "--failsafe-pcsv",
        type=float,
        default=10.0,
        metavar="PCT",
        help="PCSV duty on command timeout (default: 10)",
    )
    parser.add_argument(
        "--failsafe-sol",
        type=float,
        default=0.0,
        metavar="PCT",
        help="SOL duty on command timeout (default: 0)",
    )
    parser.add_argument(
        "--timeout-ms",
        type=float,
        default=50.0,
        metavar="MS",
        help="command timeout before failsafe, realtime (default: 50)",
    )
    parser.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        metavar="N",
        help="run the TCU under SCHED_FIFO at priority N (1-99; needs CAP_SYS_NICE), "
        "for a low step jitter on a busy machine (default: 0, normal scheduling)",
    )
    parser.set_defaults(func=run)


def plant_cache_is_cold() -> bool:
    """Whether numba must compile the plant kernel first (no valid on-disk cache for it).

    Reads numba's cache index of the kernel's entry points; if numba's internals do not
    tell, assumes a compile.
    """
    from rig.plant import kernel

    entry_points: tuple[Any, ...] = (kernel.run, kernel.advance)
    try:
        return not all(function._cache._cache_file._load_index() for function in entry_points)
    except (AttributeError, OSError, ValueError):
        return True


def run(args: argparse.Namespace) -> int:
    from rig import status
    from rig.bus import describe_bus, open_bus
    from rig.faults import FaultInjector, parse_spec
    from rig.plant import Plant, load_params
    from rig.tcu import TcuConfig, TcuCore, TcuRunner
    from rig.tcu.clock import use_realtime_priority

    for option in ("failsafe_pcsv", "failsafe_sol"):
        value = getattr(args, option)
        if not 0.0 <= value <= 100.0:
            raise ConfigError(
                f"--{option.replace('_', '-')} {value}: a duty must be within 0..100 %"
            )
    if not 0 < args.timeout_ms < math.inf:  # also refuses NaN
        raise ConfigError(f"--timeout-ms {args.timeout_ms}: must be positive and finite")
    specs = [parse_spec(text) for text in args.fault]
    params = load_params(args.plant_params)
    if plant_cache_is_cold():
        print(
            "rig tcu: compiling the plant model (numba, about 20 s, once: the result is cached)",
            file=sys.stderr,
            flush=True,
        )
    plant = Plant(params, oil_temp_c=args.oil_temp, seed=args.seed, noise=not args.no_noise)
    config = TcuConfig(
        clock=Clock(args.clock),
        failsafe_pcsv=args.failsafe_pcsv,
        failsafe_sol=args.failsafe_sol,
        timeout_s=args.timeout_ms / 1e3,
        oil_temp_c=args.oil_temp,
    )
    faults = FaultInjector(plant, seed=args.seed)
    for spec in specs:
        faults.schedule(spec)
    core = TcuCore(plant, config, faults=faults)
    # Everything loaded so far lives until exit: keep the collector from walking it again, in the
    # step loop (pauses) and at interpreter exit (0.5-2 s of CPU for python-can's, asammdf's and
    # numba's modules, which made a stopped TCU miss its supervisor's deadline on a busy machine).
    gc.freeze()
    if args.rt_priority:
        problem = use_realtime_priority(args.rt_priority)
        if problem is not None:
            log.warning("%s; running with normal scheduling", problem)
    with open_bus(args) as bus:
        runner = TcuRunner(bus, core)
        # Held through the summary too: a second stop signal must not cut the report short.
        with handle_signals(lambda _: runner.stop(), signal.SIGTERM, signal.SIGINT):
            try:
                runner.announce()
                where = describe_bus(bus)
                status.report_ready(
                    bus=where, clock=args.clock, faults=[str(spec) for spec in specs]
                )  # before the line some still read
                print(f"rig tcu: ready on {where} (clock {args.clock})", flush=True)
                runner.run()
            finally:
                summary = runner.summary()
                print(summary, file=sys.stderr, flush=True)
                status.report_result(
                    steps=summary.steps,
                    failsafe_steps=summary.failsafe_steps,
                    clamped_steps=summary.clamped_steps,
                    commands=dataclasses.asdict(summary.stats),
                    jitter=None if summary.jitter is None else dataclasses.asdict(summary.jitter),
                    summary=str(summary.stats),
                    **faults.summary(),
                )
    return 0
