"""``rig export``: a recorded log as a signal table aligned on the step tick."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "export",
        help="decode a log into a CSV signal table, one row per TCU step",
        description=(
            "Decode LOG (.log .asc .blf .csv .mf4, or a can-utils candump log) with the DBC into "
            "a CSV with columns t, step and one per signal (Message.Signal), one row per "
            "TCU_Pressure step: commands matched by tick (lockstep) or as the latest before the "
            "step (realtime), observer answers paired with the step they answer, status messages "
            "carried forward. E2E failures are counted and left out. A log of several runs (the "
            "TCU's tick restarting) gets a segment column numbering them. A torn last line of a "
            ".log, .asc or .csv (a recording killed mid-write) is dropped with a warning."
        ),
    )
    parser.add_argument("log", type=Path, metavar="LOG", help="recorded log")
    parser.add_argument(
        "-o", "--output", type=Path, required=True, metavar="OUT.csv", help="CSV to write"
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rig.export import step_table, write_csv

    # A torn last line is what a SIGKILL or a power cut leaves of a recording: the frames
    # before it are exported, with a one-line warning.
    table = step_table(args.log, allow_torn_tail=True)
    write_csv(table, args.output)
    runs = f"; {table.segments} runs, numbered in column segment" if table.segments > 1 else ""
    print(
        f"rig export: {args.output}: {len(table)} steps x {len(table.columns)} signals "
        f"(aligned by {table.aligned_by}; {table.rejected} frames failed their E2E check{runs})",
        file=sys.stderr,
    )
    return 0
