"""``rig excite``: send a profile or preset as HIL_DutyCmd frames."""

from __future__ import annotations

import argparse
import logging
import sys

from rig.bus import add_bus_arguments
from rig.profiles import add_profile_arguments, profile_from_args
from rig.subparsers._lockstep import add_lockstep_arguments, check_lockstep_arguments
from rig.vocab import CLOCKS, Clock

log = logging.getLogger("rig.excite")


class _OwnErrorsParser(argparse.ArgumentParser):
    """A subcommand parser that reports unknown options itself, with its own usage.

    argparse hands a subparser's unknown words up to the top-level parser, whose
    error shows ``rig``'s usage instead of the subcommand's.
    """

    def parse_known_args(self, args=None, namespace=None):
        namespace, extras = super().parse_known_args(args, namespace)
        if extras:
            self.error(f"unrecognized arguments: {' '.join(extras)}")
        return namespace, extras


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "excite",
        help="send a profile or preset to the TCU as HIL_DutyCmd frames",
        description=(
            "Send a profile as one HIL_DutyCmd per 10 ms step (Cmd_Tick = step index). lockstep: "
            "wait for the TCU_Pressure answer to each step (rig tcu --clock lockstep); realtime: "
            "send on a "
            "drift-free 10 ms schedule. Writes nothing but frames; a progress bar on stderr."
        ),
    )
    parser.__class__ = _OwnErrorsParser
    add_profile_arguments(parser)
    add_bus_arguments(parser)
    parser.add_argument(
        "--clock",
        choices=CLOCKS,
        default=Clock.LOCKSTEP.value,
        help="lockstep (wait for each answer) or realtime (default: %(default)s)",
    )
    add_lockstep_arguments(parser)
    parser.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        metavar="N",
        help="realtime: send under SCHED_FIFO at priority N (1-99; needs CAP_SYS_NICE) "
        "for a low send jitter on a busy machine (default: 0, normal scheduling)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rig.bus import describe_bus, open_bus
    from rig.campaign import sigterm_as_interrupt
    from rig.excite import Exciter
    from rig.tcu.clock import use_realtime_priority

    check_lockstep_arguments(args)
    profile = profile_from_args(args)
    if args.rt_priority:
        problem = use_realtime_priority(args.rt_priority)
        if problem is not None:
            log.warning("%s; running with normal scheduling", problem)
    with sigterm_as_interrupt(), open_bus(args) as bus:
        print(
            f"rig excite: {profile.name}, {len(profile.t)} steps on {describe_bus(bus)}, "
            f"clock {args.clock}",
            file=sys.stderr,
            flush=True,
        )
        result = Exciter(bus).run(
            profile,
            clock=args.clock,
            timeout_s=args.timeout,
            window=args.window,
            progress=False if args.no_progress else None,
        )
    print(f"rig excite: {result}", file=sys.stderr)
    return 0
