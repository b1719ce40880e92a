"""Count gaps in the AUTOSAR E2E counters of a recorded stream, through :mod:`rig.codec`."""

from __future__ import annotations

import logging
from collections import Counter
from pathlib import Path
from typing import Any

import can

from rig.errors import E2EError, RigError

log = logging.getLogger("rig.log")


class E2EGapCounter:
    """Per message of the CAN matrix: frames checked, counter gaps (and frames they hide),
    repeated counters, and frames failing their CRC/DLC/range check. Other frames are ignored."""

    def __init__(self, codec: Any, counter_check: Any) -> None:
        self._codec = codec
        self._check = counter_check
        self._ids = frozenset(codec.frame_id(name) for name in codec.message_names)
        self.checked: Counter[str] = Counter()
        self.gaps: Counter[str] = Counter()
        self.missing: Counter[str] = Counter()
        self.repeats: Counter[str] = Counter()
        self.failed: Counter[str] = Counter()

    @classmethod
    def for_dbc(cls, dbc_path: Path) -> E2EGapCounter | None:
        """A counter for the matrix at ``dbc_path``; ``None`` (with a warning) if it cannot load."""
        try:
            from rig.codec import Codec, CounterCheck

            return cls(Codec(dbc_path), CounterCheck())
        except (ImportError, RigError, OSError) as exc:
            log.warning("E2E counter gaps are not counted: %s", exc)
            return None

    @property
    def total_gaps(self) -> int:
        return sum(self.gaps.values())

    def observe(self, msg: can.Message) -> None:
        if msg.arbitration_id not in self._ids or msg.is_extended_id:
            return
        try:
            frame = self._codec.decode(msg)
        except E2EError as exc:
            if exc.reason != "unknown":
                self.failed[
                    self._codec.message_name(msg.arbitration_id) or hex(msg.arbitration_id)
                ] += 1
            return
        name = frame.name
        self.checked[name] += 1
        verdict = self._check.check(frame)
        if verdict == "skipped":
            self.gaps[name] += 1
            self.missing[name] += self._check.last_skipped
        elif verdict == "repeated":
            self.repeats[name] += 1

    def summary(self) -> dict[str, Any]:
        return {
            "checked": True,
            "frames_checked": dict(self.checked),
            "gaps": dict(self.gaps),
            "frames_missing_in_gaps": dict(self.missing),
            "repeated_counters": dict(self.repeats),
            "failed_check": dict(self.failed),
            "total_gaps": self.total_gaps,
        }
