"""Count gaps in the AUTOSAR E2E counters of a recorded stream (through :mod:`rig.codec`)."""

from __future__ import annotations

import logging
from collections import Counter
from pathlib import Path
from typing import Any

import can

from rig.errors import E2EError, RigError

log = logging.getLogger("rig.log")


class E2EGapCounter:
    """Per message: frames checked, counter gaps (skipped) and repeats, frames failing their check."""

    def __init__(self, codec: Any, counter_check: type) -> None:
        self._codec = codec
        self._counter_check = counter_check
        self._checks: dict[int, Any] = {}
        self._names: dict[int, str] = {}
        self.checked: Counter[str] = Counter()
        self.gaps: Counter[str] = Counter()
        self.repeats: Counter[str] = Counter()
        self.failed: Counter[str] = Counter()

    @classmethod
    def for_dbc(cls, dbc_path: Path) -> E2EGapCounter | None:
        """A counter for the CAN matrix at ``dbc_path``, or ``None`` if it cannot be loaded."""
        try:
            from rig.codec import Codec, CounterCheck
        except ImportError:
            log.warning("rig.codec is not available: E2E counter gaps are not counted")
            return None
        try:
            codec = Codec(dbc_path)
        except (RigError, OSError) as exc:
            log.warning("E2E counter gaps are not counted: %s", exc)
            return None
        return cls(codec, CounterCheck)

    @property
    def total_gaps(self) -> int:
        return sum(self.gaps.values())

    def observe(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_remote_frame:
            return
        key = msg.arbitration_id
        try:
            frame = self._codec.decode(msg)
        except E2EError as exc:
            if exc.reason != "unknown":
                self.failed[self._names.get(key, hex(key))] += 1
            return
        name = frame.name
        check = self._checks.get(key)
        if check is None:
            check = self._checks[key] = self._counter_check()
            self._names[key] = name
        self.checked[name] += 1
        verdict = check.check(frame.counter)
        if verdict == "skipped":
            self.gaps[name] += 1
        elif verdict == "repeated":
            self.repeats[name] += 1

    def summary(self) -> dict[str, Any]:
        return {
            "checked": True,
            "frames_checked": dict(self.checked),
            "gaps": dict(self.gaps),
            "repeats": dict(self.repeats),
            "failed_check": dict(self.failed),
            "total_gaps": self.total_gaps,
        }
