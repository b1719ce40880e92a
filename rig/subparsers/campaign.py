"""``rig campaign``: run every preset on the bus, one log per experiment."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rig.bus import add_bus_arguments
from rig.errors import ConfigError
from rig.subparsers._lockstep import add_lockstep_arguments, check_lockstep_arguments
from rig.vocab import CAMPAIGN_ORDER, CLOCKS, Clock


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "campaign",
        help="run the eleven presets through TCU, logger and sender, one log per experiment",
        description=(
            "If no bus is configured, bring up a private one (a loopback hub of its own, or a "
            "vcan where SocketCAN allows) and take it down at the end; a bus it did not start is "
            "never touched. For each preset start rig log and rig tcu as processes, send the "
            "preset, stop both and check the log (lockstep: one answer per command). Writes "
            "DIR/<preset><format> and its sidecar metadata. Leaves no process behind."
        ),
    )
    parser.add_argument(
        "-o", "--output", required=True, type=Path, metavar="DIR", help="output directory"
    )
    parser.add_argument(
        "--clock", choices=CLOCKS, default=str(Clock.LOCKSTEP), help="default: %(default)s"
    )
    parser.add_argument(
        "--presets",
        nargs="+",
        default=list(CAMPAIGN_ORDER),
        metavar="PRESET",
        help=f"presets to run, in order (default: {' '.join(CAMPAIGN_ORDER)})",
    )
    parser.add_argument(
        "--format",
        default=".log",
        metavar="SUFFIX",
        help="log format by suffix: .log .asc .blf .csv .mf4 (default: %(default)s)",
    )
    add_lockstep_arguments(parser)
    parser.add_argument(
        "--faults",
        type=Path,
        metavar="FILE",
        help="fault plan (TOML, [[experiment]] tables of preset, faults = [SPEC...], repeat): "
        "run these experiments instead of --presets, each TCU with its faults, the ground "
        "truth in each log's sidecar; logs DIR/NNN-<preset>-<faults><format> (docs/faults.md)",
    )
    parser.add_argument(
        "--calibration",
        type=Path,
        metavar="FILE",
        help="with --faults: diagnose every log with this detector calibration (diagnosis.npz, "
        "from rig observe --calibrate or benchmarks/diagnosis.py) and the --models, and write "
        "DIR/diagnosis.md, "
        "DIR/diagnosis.json and a figure per log",
    )
    parser.add_argument(
        "--models",
        type=Path,
        metavar="DIR",
        help="observer models for --calibration (default: the shipped ones)",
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
        "--failsafe-pcsv",
        type=float,
        metavar="PCT",
        help="PCSV duty on command timeout (default: rig tcu's)",
    )
    tcu.add_argument(
        "--failsafe-sol",
        type=float,
        metavar="PCT",
        help="SOL duty on command timeout (default: rig tcu's)",
    )
    tcu.add_argument(
        "--timeout-ms",
        type=float,
        metavar="MS",
        help="command timeout before failsafe (default: rig tcu's)",
    )
    tcu.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        metavar="N",
        help="run rig tcu under SCHED_FIFO at priority N (default: 0, normal scheduling)",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rig.campaign import (
        CampaignConfig,
        bus_args_from_namespace,
        run_campaign,
        sigterm_as_interrupt,
    )
    from rig.campaign.faultplan import load_fault_plan
    from rig.status import report_ready, report_result

    suffix = args.format if args.format.startswith(".") else f".{args.format}"
    check_lockstep_arguments(args)
    if args.calibration is not None and args.faults is None:
        raise ConfigError("--calibration needs --faults")
    plan = () if args.faults is None else load_fault_plan(args.faults, Clock(args.clock))
    config = CampaignConfig(
        out_dir=args.output,
        clock=Clock(args.clock),
        presets=args.presets,
        suffix=suffix,
        bus_args=bus_args_from_namespace(args),
        plant_params=args.plant_params,
        oil_temp_c=args.oil_temp,
        seed=args.seed,
        noise=not args.no_noise,
        rt_priority=args.rt_priority,
        # options not given keep CampaignConfig's defaults, which are rig tcu's
        **{
            option: getattr(args, option)
            for option in ("failsafe_pcsv", "failsafe_sol", "timeout_ms")
            if getattr(args, option) is not None
        },
        answer_timeout_s=args.timeout,
        window=args.window,
        progress=False if args.no_progress else None,
        fault_plan=plan,
    )
    with sigterm_as_interrupt():
        records = run_campaign(config, ready=lambda fields: report_ready(**fields))
    report_result(
        experiments=[
            {
                "preset": record.preset,
                "faults": record.tcu_result.get("faults", []),
                "steps": record.result.steps,
                "frames_logged": record.frames_logged,
                "log": str(record.log_path),
            }
            for record in records
        ]
    )
    print(f"{'experiment':<10} {'steps':>7} {'wall s':>7} {'speed':>7} {'frames':>8}  log")
    for record in records:
        result = record.result
        print(
            f"{record.preset:<10} {result.steps:>7} {result.wall_s:>7.2f} {result.speed:>6.1f}x "
            f"{record.frames_logged:>8}  {record.log_path}"
        )
    print(f"rig campaign: {len(records)} experiments in {args.output}", file=sys.stderr)
    if args.calibration is not None:
        write_diagnosis(args, [record.log_path for record in records])
    return 0


def write_diagnosis(args: argparse.Namespace, logs: list[Path]) -> None:
    """The diagnosis report of a fault campaign's logs, in the output directory."""
    import json

    import rig
    from rig.diagnosis.report import campaign_report

    models = args.models or Path(rig.__file__).parent / "models"
    report = campaign_report(logs, models, args.calibration, figures=args.output)
    (args.output / "diagnosis.md").write_text(report.markdown())
    (args.output / "diagnosis.json").write_text(
        json.dumps(report.as_dict(), indent=2, default=float) + "\n"
    )
    print(report.markdown(), end="")
