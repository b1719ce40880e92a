"""One row per ``TCU_Pressure`` step, one column per signal of the CAN matrix.

Alignment rules (the same a reader of a real TCU trace would apply):

- ``TCU_Pressure`` defines the rows; ``Step_Tick`` is unwrapped into ``step``.
- ``HIL_DutyCmd``: the command applied in that step. In lockstep logs (as
  ``TCU_Status.Clock_Mode`` says; without status frames, when most ``Cmd_Tick``
  values equal a ``Step_Tick``) matched by tick; otherwise the latest command
  received before the step's ``TCU_Pressure``.
- ``OBS_Pressure``: the observer's answer to that step, i.e. each
  ``OBS_Pressure`` belongs to the oldest ``TCU_Pressure`` not yet answered.
- Every other message (status, statistics): its latest frame at or before the
  row, carried forward.

Frames that fail their E2E check are counted and left out; frames outside the
matrix are ignored. Missing values are NaN.
"""

from __future__ import annotations

import bisect
import csv
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rig.codec import Codec, Unwrapper
from rig.errors import E2EError, LogFormatError
from rig.logio import read_frames

PRESSURE = "TCU_Pressure"
COMMAND = "HIL_DutyCmd"
ANSWER = "OBS_Pressure"
STATUS = "TCU_Status"
#: Without TCU_Status frames: lockstep when at least this share of steps has a command with the same tick.
LOCKSTEP_SHARE = 0.9


def pairs_by_tick(step_ticks: list[int], command_ticks: set[int], clock_modes: list[int]) -> bool:
    """Whether a log's commands pair with its steps by tick (lockstep) rather than by time (realtime).

    ``clock_modes``: the ``TCU_Status.Clock_Mode`` values seen (1 lockstep, 0 realtime).
    """
    if clock_modes:
        return bool(clock_modes[-1])
    return sum(tick in command_ticks for tick in step_ticks) >= LOCKSTEP_SHARE * len(step_ticks)


@dataclass
class StepTable:
    source: str
    step: np.ndarray  # unwrapped Step_Tick
    t: np.ndarray  # timestamp of the step's TCU_Pressure (s)
    columns: dict[str, np.ndarray]  # "Message.Signal" -> values per step
    aligned_by: str  # "tick" or "time"
    rejected: int  # frames that failed their E2E check

    def __len__(self) -> int:
        return int(self.step.size)

    def column(self, message: str, signal: str) -> np.ndarray:
        return self.columns[f"{message}.{signal}"]


def step_table(path: str | Path, codec: Codec | None = None) -> StepTable:
    """Decode ``path`` (any format ``rig log`` writes, or candump) into a :class:`StepTable`."""
    path = Path(path)
    codec = codec or Codec()
    rows: list[tuple[int, float, dict]] = []
    commands: list[tuple[int, float, dict]] = []
    answers: dict[int, dict] = {}
    carried: dict[int, dict[str, dict]] = {}
    latest: dict[str, dict] = {}
    unanswered: deque[int] = deque()
    step_unwrap, cmd_unwrap = Unwrapper(16), Unwrapper(16)
    names: dict[str, list[str]] = {}
    clock_modes: list[int] = []
    rejected = 0
    for msg in read_frames(path):
        try:
            frame = codec.decode(msg)
        except E2EError as exc:
            rejected += exc.reason != "unknown"
            continue
        names.setdefault(frame.name, list(frame.signals))
        if frame.name == PRESSURE:
            unanswered.append(len(rows))
            carried[len(rows)] = dict(latest)
            rows.append(
                (step_unwrap.unwrap(frame.signals["Step_Tick"]), frame.timestamp, frame.signals)
            )
        elif frame.name == COMMAND:
            commands.append(
                (cmd_unwrap.unwrap(frame.signals["Cmd_Tick"]), frame.timestamp, frame.signals)
            )
        elif frame.name == ANSWER:
            if unanswered:
                answers[unanswered.popleft()] = frame.signals
        else:
            latest[frame.name] = frame.signals
            if frame.name == STATUS:
                clock_modes.append(int(frame.signals["Clock_Mode"]))
    if not rows:
        raise LogFormatError(
            f"{path}: no valid {PRESSURE} frames to align on"
            + (f" ({rejected} frames failed their E2E check)" if rejected else "")
        )
    by_tick = {tick: signals for tick, _, signals in commands}
    lockstep = pairs_by_tick([tick for tick, _, _ in rows], set(by_tick), clock_modes)
    command_times = [t for _, t, _ in commands]

    def command_for(tick: int, t: float) -> dict | None:
        if lockstep:
            return by_tick.get(tick)
        i = bisect.bisect_right(command_times, t) - 1
        return commands[i][2] if i >= 0 else None

    per_row = []
    for i, (tick, t, signals) in enumerate(rows):
        values = {
            PRESSURE: signals,
            COMMAND: command_for(tick, t),
            ANSWER: answers.get(i),
            **carried[i],
        }
        per_row.append(values)
    order = [PRESSURE, COMMAND, ANSWER] + sorted(
        n for n in names if n not in (PRESSURE, COMMAND, ANSWER)
    )
    columns: dict[str, np.ndarray] = {}
    for message in order:
        for signal in names.get(message, []):
            columns[f"{message}.{signal}"] = np.array(
                [
                    float(v[message][signal]) if v.get(message) is not None else np.nan
                    for v in per_row
                ]
            )
    return StepTable(
        source=str(path),
        step=np.array([tick for tick, _, _ in rows], dtype=np.int64),
        t=np.array([t for _, t, _ in rows]),
        columns=columns,
        aligned_by="tick" if lockstep else "time",
        rejected=rejected,
    )


def write_csv(table: StepTable, out: str | Path) -> Path:
    """``t,step,<Message.Signal>...``: one row per step, empty cells where no value is known."""
    out = Path(out)
    try:
        with out.open("w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(["t", "step", *table.columns])
            data = np.column_stack([table.t, table.step, *table.columns.values()])
            for row in data:
                writer.writerow(
                    [
                        f"{row[0]:.6f}",
                        int(row[1]),
                        *("" if np.isnan(v) else f"{v:.6g}" for v in row[2:]),
                    ]
                )
    except OSError as exc:
        raise LogFormatError(f"{out}: cannot write: {exc.strerror or exc}") from None
    return out
