"""``rig fault``: inject a fault into the running emulated TCU with one ``HIL_FaultCmd``."""

from __future__ import annotations

import argparse
import sys

from rig.bus import add_bus_arguments


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "fault",
        help="inject a fault into the running TCU (HIL_FaultCmd), or clear them all",
        description=(
            "Send one E2E-protected HIL_FaultCmd to rig tcu. SPEC is "
            "KIND[:onset=S,magnitude=M,ramp=S,duration=S]; onset is plant time from receipt "
            "(0-409.5 s), ramp and duration 0-51.1 s (0: a step; for good). 'clear' ends every "
            "fault. The TCU counts rejected commands in TCU_FaultStatus. Kinds: docs/faults.md."
        ),
    )
    add_bus_arguments(parser)
    parser.add_argument("spec", metavar="SPEC", help="fault to inject, or 'clear'")
    parser.set_defaults(func=run)


def fault_command_signals(text: str) -> dict[str, float | int]:
    """The ``HIL_FaultCmd`` signals for SPEC ``text`` (``clear``: clear every fault)."""
    from rig.faults import CLEAR_ALL, parse_spec

    if text.strip() == "clear":
        return {"Fault_Code": CLEAR_ALL}
    spec = parse_spec(text)
    return {
        "Fault_Code": spec.definition.code,
        "Fault_Magnitude": spec.value,
        "Fault_Onset_Delay": spec.onset,
        "Fault_Ramp": spec.ramp,
        "Fault_Duration": spec.duration,
    }


def run(args: argparse.Namespace) -> int:
    from rig.bus import describe_bus, open_bus
    from rig.codec import Codec
    from rig.errors import BusError, ConfigError, E2EError
    from rig.vocab import FAULT_COMMAND

    signals = fault_command_signals(args.spec)
    codec = Codec()
    try:
        frame = codec.encode(FAULT_COMMAND, signals)
    except E2EError as exc:  # onset, ramp or duration beyond the DBC's signal range
        raise ConfigError(f"fault {args.spec!r}: {exc}") from None
    with open_bus(args) as bus:
        try:
            bus.send(frame)
        except Exception as exc:  # python-can backends raise many kinds
            raise BusError(f"bus lost while sending {FAULT_COMMAND}: {exc}") from exc
        print(f"rig fault: sent {args.spec} on {describe_bus(bus)}", file=sys.stderr)
    return 0
