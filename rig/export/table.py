"""One row per ``TCU_Pressure`` step, one column per signal of the CAN matrix.

The rows come from the one log aligner, :func:`rig.export.align.align_log` (its
docstring states the alignment, segment and reject rules). Missing values are NaN.
A log holding several runs (segments) gets a ``segment`` column numbering them
from 1; ``step`` counts within each run.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rig.codec import Codec
from rig.errors import LogFormatError
from rig.export.align import Signals, align_log
from rig.vocab import COMMAND, OBSERVED, PRESSURE


@dataclass
class StepTable:
    source: str
    step: np.ndarray  # Step_Tick unwrapped within its segment
    t: np.ndarray  # timestamp of the step's TCU_Pressure (s)
    columns: dict[str, np.ndarray]  # "Message.Signal" -> values per step
    aligned_by: str  # "tick" or "time"
    rejected: int  # frames that failed their E2E check
    segment: np.ndarray  # the run each step belongs to, from 0

    def __len__(self) -> int:
        return int(self.step.size)

    @property
    def segments(self) -> int:
        """How many runs the log holds (1 for a log of one experiment)."""
        return int(self.segment.max()) + 1 if self.segment.size else 0

    def column(self, message: str, signal: str) -> np.ndarray:
        return self.columns[f"{message}.{signal}"]


def step_table(
    path: str | Path, codec: Codec | None = None, *, allow_torn_tail: bool = False
) -> StepTable:
    """Decode ``path`` (any format ``rig log`` writes, or candump) into a :class:`StepTable`;
    ``allow_torn_tail`` as for :func:`~rig.export.align.align_log`."""
    aligned = align_log(path, codec, allow_torn_tail=allow_torn_tail)
    if not aligned.rows:
        raise LogFormatError(
            f"{path}: no valid {PRESSURE} frames to align on"
            + (f" ({aligned.rejected} frames failed their E2E check)" if aligned.rejected else "")
        )
    names = aligned.names
    first = (PRESSURE, COMMAND, OBSERVED)
    order = [*first, *sorted(n for n in names if n not in first)]
    per_row: list[dict[str, Signals | None]] = [
        {PRESSURE: row.pressure, COMMAND: row.command, OBSERVED: row.answer, **row.carried}
        for row in aligned.rows
    ]
    columns: dict[str, np.ndarray] = {}
    for message in order:
        for signal in names.get(message, []):
            columns[f"{message}.{signal}"] = np.array(
                [
                    np.nan if (values := v.get(message)) is None else float(values[signal])
                    for v in per_row
                ]
            )
    return StepTable(
        source=str(path),
        step=np.array([row.step for row in aligned.rows], dtype=np.int64),
        t=np.array([row.t for row in aligned.rows]),
        columns=columns,
        aligned_by=aligned.aligned_by,
        rejected=aligned.rejected,
        segment=np.array([row.segment for row in aligned.rows], dtype=np.int64),
    )


def write_csv(table: StepTable, out: str | Path) -> Path:
    """``t,step,<Message.Signal>...``: one row per step, empty cells where no value is known.

    A table of several runs has a ``segment`` column (1, 2, ...) after ``step``.
    """
    out = Path(out)
    several = table.segments > 1
    try:
        with out.open("w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(["t", "step", *(["segment"] if several else []), *table.columns])
            data = np.column_stack([table.t, table.step, table.segment, *table.columns.values()])
            for row in data:
                writer.writerow(
                    [
                        f"{row[0]:.6f}",
                        int(row[1]),
                        *([int(row[2]) + 1] if several else []),
                        *("" if np.isnan(v) else f"{v:.6g}" for v in row[3:]),
                    ]
                )
    except OSError as exc:
        raise LogFormatError(f"{out}: cannot write: {exc.strerror or exc}") from None
    return out
