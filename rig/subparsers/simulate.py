"""``rig simulate``: run a profile or preset through the plant offline, no bus involved."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import TYPE_CHECKING

from rig.errors import ConfigError
from rig.profiles import add_profile_arguments, profile_from_args
from rig.vocab import STEP_S

if TYPE_CHECKING:
    from rig.plant import SimResult

log = logging.getLogger("rig.simulate")


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "simulate",
        help="simulate a profile or preset through the plant offline (CSV, optional plot)",
        description=(
            "Run PROFILE or PRESET through the first-principles plant and write the 10 ms "
            "trajectory as CSV with columns t,pcsv_duty,sol_duty,p_line,p_eff (s, %, %, bar, bar). "
            "Row k: the duties applied from t and the sensed pressures at the end of that step. "
            "--seed seeds both the profile's random draws and the sensor noise."
        ),
    )
    add_profile_arguments(parser)
    plant = parser.add_argument_group("plant")
    plant.add_argument(
        "--plant-params", metavar="FILE", help="plant parameter file (TOML); default: shipped"
    )
    plant.add_argument(
        "--oil-temp",
        type=float,
        default=40.0,
        metavar="C",
        help="oil temperature, -20..90 C (default: 40)",
    )
    plant.add_argument("--no-noise", action="store_true", help="switch the sensor noise off")
    parser.add_argument(
        "-o", "--output", required=True, metavar="OUT.csv", help="CSV file to write"
    )
    parser.add_argument(
        "--plot", metavar="OUT.png", help="also plot duties and pressures to this image"
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rig.plant import load_params, simulate

    profile = profile_from_args(args)
    params = load_params(args.plant_params)
    result = simulate(
        profile, params=params, oil_temp_c=args.oil_temp, seed=args.seed, noise=not args.no_noise
    )
    output = Path(args.output)
    try:
        result.write_csv(output)
    except OSError as exc:
        raise ConfigError(f"{output}: cannot write: {exc.strerror}") from None
    log.info(
        "%s: %d samples (%.2f s) of %s", output, len(result.t), len(result.t) * STEP_S, profile.name
    )
    if args.plot:
        plot(result, args.plot, title=f"{profile.name}, oil {args.oil_temp:g} C")
        log.info("%s: plot written", args.plot)
    return 0


def plot(result: SimResult, path: str | Path, title: str = "") -> None:
    """Duties on top, pressures below, on a shared time axis, like the paper's figures."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (top, bottom) = plt.subplots(2, 1, sharex=True, figsize=(9, 6), height_ratios=(1, 2))
    top.plot(result.t, result.pcsv_duty, label="PCSV duty", color="tab:blue")
    top.plot(result.t, result.sol_duty, label="SOL duty", color="tab:orange")
    top.set_ylabel("duty (%)")
    top.set_ylim(-5, 105)
    top.legend(loc="upper right", fontsize="small")
    top.grid(alpha=0.3)
    if title:
        top.set_title(title)
    bottom.plot(result.t, result.p_line, label="line pressure", color="tab:gray", lw=0.8)
    bottom.plot(result.t, result.p_eff, label="effective clutch pressure", color="tab:red", lw=0.8)
    bottom.set_xlabel("time (s)")
    bottom.set_ylabel("pressure (bar)")
    bottom.legend(loc="upper right", fontsize="small")
    bottom.grid(alpha=0.3)
    fig.tight_layout()
    try:
        fig.savefig(path, dpi=120)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot write plot: {exc.strerror}") from None
    finally:
        plt.close(fig)
