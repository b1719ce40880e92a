"""The ``rig`` command line: one module per subcommand in :mod:`rig.subparsers`.

Each subcommand module defines ``add_subparser(subparsers)`` which registers its
parser and sets ``func`` (called with the parsed namespace, returns an exit code).
A subcommand is named like its module; a module whose name starts with ``_`` holds
helpers the subcommands share and is none. Only the module of the subcommand being
run is imported, and the modules import their heavy dependencies in ``func``, so
a process pays for what it uses (``rig tcu`` never loads torch or matplotlib).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import pkgutil
import sys
from collections.abc import Sequence

from rig import __version__, subparsers
from rig.campaign.supervisor import die_with_supervisor
from rig.errors import RigError


def subcommand_names() -> list[str]:
    """The modules of :mod:`rig.subparsers` that are subcommands: all but those named ``_*``
    (helpers the subcommands share)."""
    return sorted(
        info.name
        for info in pkgutil.iter_modules(subparsers.__path__)
        if not info.name.startswith("_")
    )


def invoked_subcommand(argv: Sequence[str]) -> str | None:
    """The subcommand ``argv`` runs, if it names one after ``rig``'s own ``-v`` flags."""
    for word in argv:
        if word == "--verbose" or (len(word) > 1 and word[0] == "-" and set(word[1:]) == {"v"}):
            continue
        return word if word in subcommand_names() else None
    return None


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The ``rig`` parser with every subcommand, or with just ``only`` (the one being run)."""
    parser = argparse.ArgumentParser(
        prog="rig",
        description="CAN-bus HIL rig for automatic-transmission hydraulics (You & Hahn 2012).",
    )
    parser.add_argument("--version", action="version", version=f"rig {__version__}")
    parser.add_argument(
        "-v",
        "--verbose",
        action="count",
        default=0,
        help="more log output on stderr (-vv for debug)",
    )
    sub = parser.add_subparsers(title="subcommands", dest="subcommand", metavar="COMMAND")
    sub.required = True
    for name in [only] if only else subcommand_names():
        importlib.import_module(f"{subparsers.__name__}.{name}").add_subparser(sub)
    return parser


def configure_logging(verbosity: int) -> None:
    """Journal-friendly stderr logging: ``LEVEL name: message``, no timestamps."""
    level = logging.WARNING - 10 * min(verbosity, 2) if verbosity else logging.INFO
    logging.basicConfig(
        level=level, stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s"
    )
    if verbosity < 2:
        logging.getLogger("can").setLevel(logging.WARNING)
        logging.getLogger("matplotlib").setLevel(logging.WARNING)
        logging.getLogger("numba").setLevel(logging.WARNING)
        logging.getLogger("numexpr").setLevel(logging.WARNING)


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(only=invoked_subcommand(argv))
    args = parser.parse_args(argv)
    configure_logging(args.verbose)
    die_with_supervisor()
    try:
        return int(args.func(args) or 0)
    except RigError as exc:
        print(f"rig {args.subcommand}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"rig {args.subcommand}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
