"""Generate ``docs/can_matrix.md`` from the DBC: ``python -m rig.codec.doc [-o FILE] [--check]``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import rig
from rig.codec import Codec
from rig.errors import ConfigError


def _overflow(signal) -> str:
    attribute = signal.dbc.attributes.get("Overflow") if signal.dbc else None
    return attribute.definition.choices[attribute.value].lower() if attribute else "range-checked"


def _number(value) -> str:
    return "" if value is None else f"{value:g}"


def render(dbc_path: str | Path = rig.DBC_PATH) -> str:
    """The CAN matrix as Markdown; :class:`ConfigError` if the DBC cannot be loaded.

    The DBC is loaded by :class:`Codec`, so a matrix the rig would refuse is refused here too.
    """
    db = Codec(dbc_path).db
    dbc: Any = db.dbc
    bus = db.buses[0] if db.buses else None
    lines = [
        "# CAN matrix",
        "",
        f"Generated from `dbc/{Path(dbc_path).name}` by `python -m rig.codec.doc`; "
        "do not edit by hand.",
        "",
        (bus.comment if bus and bus.comment else ""),
        "",
        f"Baudrate: {dbc.attributes['Baudrate'].value} bit/s. Nodes:",
        "",
        *(f"- `{node.name}`: {node.comment}" for node in db.nodes),
        "",
        "| message | id | DLC | cycle (ms) | sender | receivers | E2E data IDs (counter 0..15) |",
        "|---|---|---|---|---|---|---|",
    ]
    for message in db.messages:
        specifics: Any = message.dbc
        ids = specifics.attributes["E2E_DataIDList"].value.split(",")
        receivers = sorted({r for s in message.signals for r in s.receivers})
        lines.append(
            f"| `{message.name}` | 0x{message.frame_id:03X} | {message.length} "
            f"| {message.cycle_time} | "
            f"{', '.join(message.senders)} | {', '.join(receivers)} | {ids[0]}-{ids[-1]} |"
        )
    for message in db.messages:
        lines += [
            "",
            f"## {message.name} (0x{message.frame_id:03X}, every {message.cycle_time} ms, "
            f"from {', '.join(message.senders)})",
            "",
            message.comment or "",
            "",
            "| signal | start bit | length | order | signed | scale | offset | min | max | unit "
            "| overflow | values | comment |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        e2e = (f"{message.name}_CRC", f"{message.name}_Counter")
        for s in message.signals:
            values = (
                ", ".join(f"{k}={v}" for k, v in sorted(s.choices.items())) if s.choices else ""
            )
            lines.append(
                f"| `{s.name}` | {s.start} | {s.length} "
                f"| {'Intel' if s.byte_order == 'little_endian' else 'Motorola'} | "
                f"{'yes' if s.is_signed else 'no'} | {s.scale:g} | {s.offset:g} "
                f"| {_number(s.minimum)} | {_number(s.maximum)} | {s.unit or ''} "
                f"| {'E2E' if s.name in e2e else _overflow(s)} | "
                f"{values} | {s.comment or ''} |"
            )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m rig.codec.doc", description=__doc__)
    parser.add_argument("--dbc", default=str(rig.DBC_PATH), help="DBC file (default: the rig's)")
    parser.add_argument(
        "-o",
        "--output",
        default=str(rig.PROJECT_ROOT / "docs" / "can_matrix.md"),
        help="Markdown file to write (default docs/can_matrix.md)",
    )
    parser.add_argument(
        "--check", action="store_true", help="only check that the file is up to date"
    )
    args = parser.parse_args(argv)
    try:
        text = render(args.dbc)
    except ConfigError as exc:
        print(f"python -m rig.codec.doc: error: {exc}", file=sys.stderr)
        return exc.exit_code
    output = Path(args.output)
    if args.check:
        current = output.read_text(encoding="utf-8") if output.exists() else ""
        if current != text:
            print(f"{output} is out of date: run python -m rig.codec.doc", file=sys.stderr)
            return 1
        return 0
    output.write_text(text, encoding="utf-8")
    print(f"wrote {output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
