"""``rig campaign``: run every preset on the bus, one log per experiment."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rig.bus import add_bus_arguments
from rig.campaign import CAMPAIGN_PRESETS
from rig.errors import ConfigError
from rig.excite import CLOCKS, DEFAULT_WINDOW


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "campaign",
        help="run the seven presets through TCU, logger and sender, one log per experiment",
        description=(
            "Bring the bus up if none is configured, then for each preset start rig log and rig tcu as "
            "processes, send the preset, stop both and check the log (lockstep: one answer per command). "
            "Writes DIR/<preset><format> and its sidecar metadata. Leaves no process behind."
        ),
    )
    parser.add_argument(
        "-o", "--output", required=True, type=Path, metavar="DIR", help="output directory"
    )
    parser.add_argument("--clock", choices=CLOCKS, default="lockstep", help="default: %(default)s")
    parser.add_argument(
        "--presets",
        nargs="+",
        default=list(CAMPAIGN_PRESETS),
        metavar="PRESET",
        help=f"presets to run, in order (default: {' '.join(CAMPAIGN_PRESETS)})",
    )
    parser.add_argument(
        "--format",
        default=".log",
        metavar="SUFFIX",
        help="log format by suffix: .log .asc .blf .csv .mf4 (default: %(default)s)",
    )
    parser.add_argument(
        "--timeout",
        type=float,
        default=1.0,
        metavar="S",
        help="lockstep: longest wait for one TCU_Pressure answer (default: %(default)s s)",
    )
    parser.add_argument(
        "--window",
        type=int,
        default=DEFAULT_WINDOW,
        metavar="N",
        help="lockstep: commands sent ahead of their answers (default: %(default)s)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_bus_arguments(parser)
    tcu = parser.add_argument_group("tcu options", "passed to every rig tcu")
    tcu.add_argument(
        "--plant-params", metavar="FILE", help="plant parameter file (default: shipped)"
    )
    tcu.add_argument(
        "--oil-temp", type=float, default=40.0, metavar="C", help="oil temperature (default: 40)"
    )
    tcu.add_argument(
        "--seed",
        type=int,
        default=0,
        metavar="N",
        help="noise seed of the first experiment; experiment i uses N+i (default: 0)",
    )
    tcu.add_argument("--no-noise", action="store_true", help="noise-free plant")
    tcu.add_argument(
        "--failsafe-pcsv", type=float, metavar="PCT", help="PCSV duty on command timeout"
    )
    tcu.add_argument(
        "--failsafe-sol", type=float, metavar="PCT", help="SOL duty on command timeout"
    )
    tcu.add_argument(
        "--timeout-ms", type=float, metavar="MS", help="command timeout before failsafe"
    )
    tcu.add_argument(
        "--rt-priority", type=int, metavar="N", help="run rig tcu under SCHED_FIFO at priority N"
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rig.campaign import (
        CampaignConfig,
        bus_args_from_namespace,
        run_campaign,
        sigterm_as_interrupt,
    )

    suffix = args.format if args.format.startswith(".") else f".{args.format}"
    if args.timeout <= 0:
        raise ConfigError(f"--timeout {args.timeout}: must be positive")
    if args.window < 1:
        raise ConfigError(f"--window {args.window}: must be at least 1")
    tcu_args: list[str] = []
    for option in ("failsafe_pcsv", "failsafe_sol", "timeout_ms", "rt_priority"):
        value = getattr(args, option)
        if value is not None:
            tcu_args += [f"--{option.replace('_', '-')}", str(value)]
    config = CampaignConfig(
        out_dir=args.output,
        clock=args.clock,
        presets=args.presets,
        suffix=suffix,
        bus_args=bus_args_from_namespace(args),
        plant_params=args.plant_params,
        oil_temp_c=args.oil_temp,
        seed=args.seed,
        noise=not args.no_noise,
        tcu_args=tcu_args,
        answer_timeout_s=args.timeout,
        window=args.window,
        progress=False if args.no_progress else None,
    )
    with sigterm_as_interrupt():
        records = run_campaign(config)
    print(f"{'experiment':<10} {'steps':>7} {'wall s':>7} {'speed':>7} {'frames':>8}  log")
    for record in records:
        result = record.result
        print(
            f"{record.preset:<10} {result.steps:>7} {result.wall_s:>7.2f} {result.speed:>6.1f}x "
            f"{record.frames_logged:>8}  {record.log_path}"
        )
    print(f"rig campaign: {len(records)} experiments in {args.output}", file=sys.stderr)
    return 0
