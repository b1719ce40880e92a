"""Generalization suite on a models directory: held-out signals, oil temperatures and units.

Runs :func:`rig.suite.run_suite` (every family x oil temperature x unit, offline on
the plant, scored with the identifier's metrics) and prints the spreads (median,
90 % worst-side percentile, worst) by family, temperature, unit and family x
temperature against the issue's bars, then every experiment. Optionally writes
the CSV/JSON tables and unit files (``--out``) and the coverage figure of the
shipped training presets against the validations and suite (``--coverage``).

    .venv/bin/python benchmarks/generalization.py [--models DIR] [--units 6]
        [--temps -20 40 90] [--families NAME ...] [--seed 0] [--duration 30]
        [--out DIR] [--coverage PNG]
"""

from __future__ import annotations

import argparse
import sys
import time

from rig import MODELS_DIR
from rig.suite import FAMILIES, run_suite
from rig.suite.coverage import preset_coverage_figure
from rig.suite.run import TEMPS_C, UNITS


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", default=str(MODELS_DIR), help="models directory")
    parser.add_argument("--units", type=int, default=UNITS, help="units: shipped + N-1 drawn")
    parser.add_argument("--temps", type=float, nargs="+", default=list(TEMPS_C), metavar="C")
    parser.add_argument("--families", nargs="+", choices=list(FAMILIES), metavar="NAME")
    parser.add_argument("--seed", type=int, default=0, help="suite seed (shifts every family's)")
    parser.add_argument("--duration", type=float, default=30.0, help="seconds per experiment")
    parser.add_argument("--out", metavar="DIR", help="write suite.csv, suite.json, units/*.toml")
    parser.add_argument("--coverage", metavar="PNG", help="write the coverage figure")
    args = parser.parse_args(argv)

    started = time.perf_counter()
    table = run_suite(
        args.models,
        units=args.units,
        temps=args.temps,
        families=args.families,
        seed=args.seed,
        duration=args.duration,
        out_dir=args.out,
    )
    seconds = time.perf_counter() - started
    print(
        f"generalization suite: {len(table.rows)} experiments of {args.duration:g} s "
        f"({len(set(r.family for r in table.rows))} families x {len(args.temps)} oil "
        f"temperatures x {args.units} units) in {seconds:.0f} s"
    )
    print(table.markdown())
    if args.coverage:
        path = preset_coverage_figure(args.coverage, duration=args.duration)
        print(f"coverage figure: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
