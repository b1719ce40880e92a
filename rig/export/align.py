"""The one log aligner: a recorded log onto the TCU's step grid, used by ``rig export`` and the
identifier's data set (:mod:`rig.ident.dataset`).

Rules (the same a reader of a real TCU trace would apply):

- Every valid ``TCU_Pressure`` frame is a step, in the order recorded; ``Step_Tick`` is
  unwrapped into ``step``.
- ``HIL_DutyCmd``: the command applied in that step. In lockstep logs (as
  ``TCU_Status.Clock_Mode`` says; without status frames, when most ``Cmd_Tick`` values
  equal a ``Step_Tick``) matched by tick within the same segment; otherwise the latest
  command received before the step's ``TCU_Pressure``.
- ``OBS_Pressure``: the observer's answer to that step, i.e. each ``OBS_Pressure``
  belongs to the oldest ``TCU_Pressure`` not yet answered.
- Every other message (status, statistics): its latest frame at or before the step.

**Segments.** One log can hold several runs: two ``rig excite`` runs recorded by one
``rig log`` (lockstep ticks start again at 0), or a TCU restarted mid-recording. A
tick starts a new segment when it does not continue the previous one: its forward
distance from the previous tick exceeds half the tick's range (it is nearer to going
back than forward), or it goes back after a pause of more than :data:`RESTART_GAP_S`.
A genuine wrap (65535 -> 0 in the shipped matrix) continues the segment, and so does
a forward jump of lost steps (a gap, which the identifier refuses). Ticks are
unwrapped within their segment, so each segment's steps count from its own first tick.

**Rejects.** Every frame of the matrix that fails its E2E check (CRC, DLC, range) is
counted once in :attr:`AlignedLog.rejected`, whatever the message, and left out;
frames outside the matrix are ignored.
"""

from __future__ import annotations

import bisect
from collections import deque
from collections.abc import Collection, Hashable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rig.codec import Codec
from rig.errors import E2EError
from rig.logio import read_frames
from rig.vocab import COMMAND, OBSERVED, PRESSURE, STATUS, TICK_SIGNALS, tick_modulus

#: Without TCU_Status frames: lockstep when at least this share of steps has a command of
#: the same tick.
LOCKSTEP_SHARE = 0.9
#: A tick that goes back after a pause longer than this (s) starts a new segment, even if the
#: distance would allow a wrap: a TCU running at 100 Hz never pauses that long mid-run.
RESTART_GAP_S = 1.0

Signals = dict[str, Any]


def pairs_by_tick(
    step_ticks: Sequence[Hashable], command_ticks: Collection[Hashable], clock_modes: list[int]
) -> bool:
    """Whether a log's commands pair with its steps by tick (lockstep), not by time (realtime).

    ``clock_modes``: the ``TCU_Status.Clock_Mode`` values seen (1 lockstep, 0 realtime).
    """
    if clock_modes:
        return bool(clock_modes[-1])
    return sum(tick in command_ticks for tick in step_ticks) >= LOCKSTEP_SHARE * len(step_ticks)


class SegmentedTicks:
    """Unwraps a wrapping tick into ``(segment, step)``, starting a new segment on a restart
    (see the module docstring for the rule)."""

    def __init__(self, modulus: int) -> None:
        self.modulus = modulus
        self.segment = 0
        self._raw: int | None = None
        self._step = 0
        self._time = 0.0

    def feed(self, raw: float, t: float) -> tuple[int, int]:
        """The ``(segment, step)`` of the next tick ``raw``, received at ``t`` (s)."""
        raw = int(raw)
        if self._raw is None:
            self._step = raw
        else:
            forward = (raw - self._raw) % self.modulus
            paused_back = raw < self._raw and t - self._time > RESTART_GAP_S
            if forward > self.modulus // 2 or paused_back:
                self.segment += 1
                self._step = raw
            else:
                self._step += forward
        self._raw, self._time = raw, t
        return self.segment, self._step


@dataclass
class Segment:
    """One run of a log: rows ``start`` to ``stop`` (exclusive) of :attr:`AlignedLog.rows`."""

    index: int
    start: int
    stop: int
    t_start: float
    first_step: int

    def __len__(self) -> int:
        return self.stop - self.start


@dataclass
class Row:
    """One step: its segment, unwrapped tick, time, and the signals of each message for it."""

    segment: int
    step: int
    t: float
    pressure: Signals
    command: Signals | None
    answer: Signals | None
    carried: dict[str, Signals]


@dataclass
class AlignedLog:
    """A log on the step grid; ``names`` maps each message seen to its signal names."""

    source: str
    rows: list[Row]
    names: dict[str, list[str]]
    lockstep: bool
    rejected: int
    commands: int
    segments: list[Segment] = field(default_factory=list)

    @property
    def aligned_by(self) -> str:
        return "tick" if self.lockstep else "time"


def align_log(
    path: str | Path, codec: Codec | None = None, *, allow_torn_tail: bool = False
) -> AlignedLog:
    """Decode ``path`` (any format ``rig log`` writes, or candump) onto the step grid.

    An unreadable file raises :class:`~rig.errors.LogFormatError` naming it (from
    :func:`rig.logio.read_frames`); a log without steps gives no rows (the caller says
    what it needs). ``allow_torn_tail``: a text log's torn last record is dropped with a
    warning (see :func:`~rig.logio.read_frames`).
    """
    path = Path(path)
    codec = codec or Codec()
    steps: list[tuple[int, int, float, Signals]] = []
    commands: list[tuple[tuple[int, int], float, Signals]] = []
    answers: dict[int, Signals] = {}
    carried: list[dict[str, Signals]] = []
    latest: dict[str, Signals] = {}
    unanswered: deque[int] = deque()
    step_ticks = SegmentedTicks(tick_modulus(codec, PRESSURE))
    cmd_ticks = SegmentedTicks(tick_modulus(codec, COMMAND))
    step_signal, cmd_signal = TICK_SIGNALS[PRESSURE], TICK_SIGNALS[COMMAND]
    names: dict[str, list[str]] = {}
    clock_modes: list[int] = []
    rejected = 0
    for msg in read_frames(path, allow_torn_tail=allow_torn_tail):
        try:
            frame = codec.decode(msg)
        except E2EError as exc:
            rejected += exc.reason != "unknown"
            continue
        name, signals = frame.name, frame.signals
        if name not in names:
            names[name] = list(signals)
        if name == PRESSURE:
            unanswered.append(len(steps))
            carried.append(dict(latest))
            segment, step = step_ticks.feed(signals[step_signal], frame.timestamp)
            steps.append((segment, step, frame.timestamp, signals))
        elif name == COMMAND:
            key = cmd_ticks.feed(signals[cmd_signal], frame.timestamp)
            commands.append((key, frame.timestamp, signals))
        elif name == OBSERVED:
            if unanswered:
                answers[unanswered.popleft()] = signals
        else:
            latest[name] = signals
            if name == STATUS:
                clock_modes.append(int(signals["Clock_Mode"]))
    by_tick = {key: signals for key, _, signals in commands}
    lockstep = bool(steps) and pairs_by_tick(
        [(segment, step) for segment, step, _, _ in steps], by_tick, clock_modes
    )
    command_times = [t for _, t, _ in commands]

    def command_for(segment: int, step: int, t: float) -> Signals | None:
        if lockstep:
            return by_tick.get((segment, step))
        i = bisect.bisect_right(command_times, t) - 1
        return commands[i][2] if i >= 0 else None

    rows = [
        Row(segment, step, t, signals, command_for(segment, step, t), answers.get(i), carried[i])
        for i, (segment, step, t, signals) in enumerate(steps)
    ]
    return AlignedLog(
        source=str(path),
        rows=rows,
        names=names,
        lockstep=lockstep,
        rejected=rejected,
        commands=len(commands),
        segments=_segments(rows),
    )


def _segments(rows: list[Row]) -> list[Segment]:
    segments: list[Segment] = []
    for i, row in enumerate(rows):
        if not segments or row.segment != segments[-1].index:
            if segments:
                segments[-1].stop = i
            segments.append(Segment(row.segment, i, len(rows), row.t, row.step))
    return segments


def describe_segments(aligned: AlignedLog) -> str:
    """``2 runs (#1 at 0.00 s, 400 steps; #2 at 9.00 s, 300 steps)``: where each segment
    starts, in seconds from the first step of the log."""
    origin = aligned.segments[0].t_start if aligned.segments else 0.0
    starts = "; ".join(
        f"#{s.index + 1} at {s.t_start - origin:.2f} s, {len(s)} steps" for s in aligned.segments
    )
    return f"{len(aligned.segments)} runs ({starts})"
