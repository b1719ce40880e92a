"""``rig log --force``: replace an existing log without losing it before the new one is safe.

Without ``--force`` an existing log (or its sidecar) is refused before anything is
opened. With it, the old log and its sidecar are renamed to ``<stem>.replaced<suffix>``
(a readable log name) only once the bus is open, just before the new file is created,
and deleted only when the new recording has ended cleanly. A rename is atomic, so a
SIGKILL at any moment leaves the old log under one of its two names and the new one
readable up to its last flush. An ``.mf4`` journal left by an interrupted recording is
always refused: it holds frames not yet in any log (``rig log --recover``).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

from rig.errors import LogFormatError
from rig.logio.readers import journal_path
from rig.logio.sidecar import sidecar_path

log = logging.getLogger("rig.log")


def replaced_path(path: Path) -> Path:
    """Where ``--force`` keeps the log it replaces until the new recording has ended."""
    return path.with_name(f"{path.stem}.replaced{path.suffix}")


@dataclass
class ReplacedLog:
    """The existing files at a log's name, and where they are set aside."""

    path: Path
    existing: list[Path] = field(default_factory=list)
    aside: list[tuple[Path, Path]] = field(default_factory=list)

    @classmethod
    def check(cls, path: Path, *, force: bool) -> ReplacedLog:
        """Refuse (one line) what would lose data; returns what ``--force`` will set aside."""
        journal = journal_path(path)
        if path.suffix.lower() == ".mf4" and journal.exists():
            raise LogFormatError(
                f"{journal} holds the frames of an interrupted recording of {path}: "
                f"run rig log --recover {path} first"
            )
        existing = [p for p in (path, sidecar_path(path)) if p.exists() or p.is_symlink()]
        if existing and not force:
            raise LogFormatError(
                f"{existing[0]}: exists; use --force to replace it (it is kept until the new "
                "recording has ended cleanly), or choose another name"
            )
        backup = replaced_path(path)
        for stale in (backup, sidecar_path(backup)):
            if existing and (stale.exists() or stale.is_symlink()):
                raise LogFormatError(
                    f"{stale}: exists (left by an interrupted --force recording); "
                    "move it away first"
                )
        return cls(path, existing)

    def set_aside(self) -> None:
        """Rename the existing log and sidecar out of the way (atomic, same directory)."""
        backup = replaced_path(self.path)
        for old, new in zip(
            (self.path, sidecar_path(self.path)), (backup, sidecar_path(backup)), strict=True
        ):
            if old in self.existing:
                try:
                    os.replace(old, new)
                except OSError as exc:
                    raise LogFormatError(
                        f"{old}: cannot move it aside to {new}: {exc.strerror}"
                    ) from None
                self.aside.append((old, new))

    def discard(self) -> None:
        """The new recording ended cleanly: the replaced files go."""
        for _, new in self.aside:
            try:
                new.unlink()
            except OSError as exc:
                log.warning("cannot delete the replaced %s: %s", new, exc.strerror)
        self.aside.clear()

    def restore(self) -> None:
        """No new log was created after all: the old files go back to their names."""
        for old, new in reversed(self.aside):
            try:
                os.replace(new, old)
            except OSError as exc:
                log.warning("cannot move %s back to %s: %s", new, old, exc.strerror)
        self.aside.clear()

    def keep(self) -> None:
        """The new recording failed: the replaced files stay, and the user is told where."""
        for old, new in self.aside:
            log.warning("the log replaced at %s is kept as %s", old, new)
