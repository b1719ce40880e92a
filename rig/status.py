"""Typed status reports from a rig process to the process that supervises it.

A supervisor (a campaign, the demo, a test) that starts ``rig tcu``, ``rig log``
or ``rig observe`` sets :data:`STATUS_FILE_ENV` in the child's environment to a
path in a directory of its own. The child appends one JSON object per line to
that file: ``{"event": "ready", ...}`` once it is on the bus and receiving, and
``{"event": "result", ...}`` with its summary when it stops. Nothing is ever
parsed out of the human-readable log lines, which are free to change.

Without the variable, :func:`report` does nothing: a process run by hand only
prints its log lines.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

#: Environment variable naming the status file a supervised rig process appends to.
STATUS_FILE_ENV = "RIG_STATUS_FILE"
#: A status file larger than this is not read (a status report is a few hundred bytes).
MAX_STATUS_BYTES = 1 << 20

READY = "ready"
RESULT = "result"


@dataclass(frozen=True)
class StatusEvent:
    """One report: its ``event`` (``ready`` or ``result``), the reporting pid, and its fields."""

    event: str
    pid: int
    fields: dict[str, Any] = field(default_factory=dict)


def report(event: str, **fields: Any) -> None:
    """Append ``event`` with JSON-serialisable ``fields`` to the status file, if one is set.

    One ``write`` on an ``O_APPEND`` descriptor, so concurrent reporters never
    interleave; ``O_NOFOLLOW`` so a planted symlink is never written through.
    """
    path = os.environ.get(STATUS_FILE_ENV)
    if not path:
        return
    line = json.dumps({"event": event, "pid": os.getpid(), **fields}, sort_keys=True) + "\n"
    flags = os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC
    fd = os.open(path, flags, 0o600)
    try:
        os.write(fd, line.encode())
    finally:
        os.close(fd)


def report_ready(**fields: Any) -> None:
    """Say that this process is on the bus and doing its job."""
    report(READY, **fields)


def report_result(**fields: Any) -> None:
    """Say how this process's run went (counts, figures), as it stops."""
    report(RESULT, **fields)


def read_events(path: str | Path) -> list[StatusEvent]:
    """Every complete report in ``path`` (none if it does not exist yet), oldest first.

    A last line still being written is left for the next read.
    """
    try:
        with open(path, "rb") as file:
            data = file.read(MAX_STATUS_BYTES)
    except FileNotFoundError:
        return []
    events = []
    for raw in data.split(b"\n")[:-1]:
        try:
            doc = json.loads(raw)
        except ValueError:
            continue
        if isinstance(doc, dict) and isinstance(doc.get("event"), str):
            event, pid = doc.pop("event"), doc.pop("pid", 0)
            events.append(StatusEvent(event, int(pid), doc))
    return events


def last_event(path: str | Path, event: str) -> StatusEvent | None:
    """The newest report of kind ``event`` in ``path``, or ``None``."""
    matching = [e for e in read_events(path) if e.event == event]
    return matching[-1] if matching else None


def fields_text(fields: Mapping[str, Any]) -> str:
    """A report's fields as ``key value, key value``, for one-line messages and reports."""
    return ", ".join(
        f"{key} {json.dumps(value) if isinstance(value, (dict, list)) else value}"
        for key, value in fields.items()
    )
