"""What ``rig monitor`` shows: every matrix message decoded, its E2E rejects, and pressure traces.

:class:`BusView` takes received frames (:meth:`BusView.feed`), decodes each through
:class:`rig.codec.Codec` (the one codec) and keeps, per message, the last decoded
signals, the frame count, the rejects by reason (``crc``, ``dlc``, ``range``, and
``malformed`` for anything else that fails to decode), the E2E counter gaps and
repeats (:class:`rig.codec.CounterCheck`), and a bounded trace of the signals in
:data:`TRACES`. A bad frame is counted and dropped, never raised. :meth:`BusView.lines`
renders it all as text lines, for the terminal and for the plain snapshot.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import can

from rig.codec import Codec, CounterCheck
from rig.errors import E2EError
from rig.vocab import COMMAND, OBSERVED, PRESSURE

#: The traced signals, in display order. The matrix has no control reference message
#: yet, so the commanded duties stand for the reference; then the measured pressures and
#: the observer's one-step prediction and free-run (virtual-sensor) estimate.
TRACES: tuple[tuple[str, str], ...] = (
    (COMMAND, "PCSV_Duty"),
    (COMMAND, "SOL_Duty"),
    (PRESSURE, "P_Eff"),
    (PRESSURE, "P_Line"),
    (OBSERVED, "P_Eff_Pred"),
    (OBSERVED, "P_Eff_Sim"),
)
#: Samples kept per trace: 10 s of 10 ms steps.
TRACE_SAMPLES = 1000
#: The per-message rate is the frames received within this many seconds of the newest one.
RATE_WINDOW_S = 1.0
#: Reject reasons, in display order (``malformed``: the frame failed to decode otherwise).
REJECT_REASONS = ("crc", "dlc", "range", "malformed")
#: Sparkline levels: Unicode eighth blocks, or ASCII where the output cannot encode them.
BLOCKS = "▁▂▃▄▅▆▇█"
ASCII_LEVELS = "_.-=+*#@"


@dataclass(frozen=True)
class SignalFormat:
    """How one signal is shown: decimals from its DBC scale, its unit and value names."""

    name: str
    decimals: int
    unit: str
    choices: dict[int, str]

    def text(self, value: float | int) -> str:
        if self.choices and int(value) in self.choices:
            return str(self.choices[int(value)])
        number = f"{value:.{self.decimals}f}"
        return f"{number} {self.unit}" if self.unit else number


@dataclass
class MessageStats:
    """One matrix message as seen on the bus."""

    name: str
    frame_id: int
    frames: int = 0
    rejects: Counter[str] = field(default_factory=Counter)
    counter_gaps: int = 0
    frames_lost: int = 0
    repeats: int = 0
    signals: dict[str, float | int] = field(default_factory=dict)
    arrivals: deque[float] = field(default_factory=lambda: deque(maxlen=10_000))

    @property
    def rejected(self) -> int:
        return sum(self.rejects.values())

    def rate(self) -> float:
        """Frames per second within :data:`RATE_WINDOW_S` of the newest frame."""
        if not self.arrivals:
            return 0.0
        newest, recent = self.arrivals[-1], 0
        for t in reversed(self.arrivals):
            if newest - t >= RATE_WINDOW_S:
                break
            recent += 1
        return recent / RATE_WINDOW_S


class BusView:
    """Decoded state of the bus, fed one received frame at a time (not thread-safe)."""

    def __init__(self, codec: Codec | None = None, trace_samples: int = TRACE_SAMPLES) -> None:
        self.codec = codec if codec is not None else Codec()
        self._counters = CounterCheck()
        self.messages = {
            name: MessageStats(name, self.codec.frame_id(name)) for name in self.codec.message_names
        }
        self._by_id = {stats.frame_id: stats for stats in self.messages.values()}
        self.formats = {
            name: {
                signal.name: _signal_format(signal)
                for signal in self.codec.message(name).signals
                if signal.name in self.codec.signal_names(name)
            }
            for name in self.codec.message_names
        }
        self.traces: dict[tuple[str, str], deque[float]] = {
            key: deque(maxlen=trace_samples)
            for key in TRACES
            if key[0] in self.messages and key[1] in self.formats[key[0]]
        }
        self.frames = 0
        #: Frames whose id is not in the matrix (or extended, error and remote-id frames), by id.
        self.unknown: Counter[int] = Counter()

    def feed(self, msg: can.Message) -> None:
        """Count and decode one received frame; a bad frame is counted, never raised."""
        self.frames += 1
        stats = None if msg.is_extended_id else self._by_id.get(msg.arbitration_id)
        if stats is None or msg.is_error_frame:
            self.unknown[msg.arbitration_id] += 1
            return
        stats.frames += 1
        stats.arrivals.append(msg.timestamp)
        try:
            frame = self.codec.decode(msg)
        except E2EError as exc:
            stats.rejects[exc.reason if exc.reason in REJECT_REASONS else "malformed"] += 1
            return
        except Exception:  # a frame must never stop the monitor: anything else is malformed
            stats.rejects["malformed"] += 1
            return
        verdict = self._counters.check(frame)
        if verdict == "skipped":
            stats.counter_gaps += 1
            stats.frames_lost += self._counters.last_skipped
        elif verdict == "repeated":
            stats.repeats += 1
        stats.signals = frame.signals
        for (name, signal), trace in self.traces.items():
            if name == frame.name:
                trace.append(float(frame.signals[signal]))

    def feed_all(self, messages: Iterable[can.Message]) -> None:
        for msg in messages:
            self.feed(msg)

    def summary(self) -> dict[str, object]:
        """Counts as JSON-serialisable fields (for :func:`rig.status.report_result`)."""
        return {
            "frames": self.frames,
            "unknown_frames": sum(self.unknown.values()),
            "messages": {
                name: {
                    "frames": s.frames,
                    "rejects": dict(s.rejects),
                    "counter_gaps": s.counter_gaps,
                    "frames_lost": s.frames_lost,
                    "repeats": s.repeats,
                    "last": s.signals,
                }
                for name, s in self.messages.items()
            },
        }

    def lines(self, width: int = 100, unicode: bool = True) -> list[str]:
        """The view as text lines of at most ``width`` characters."""
        out: list[str] = []
        for stats in self.messages.values():
            rejects = " ".join(f"{reason} {stats.rejects[reason]}" for reason in REJECT_REASONS)
            out.append(
                f"{stats.name} 0x{stats.frame_id:03X}  {stats.frames} frames  "
                f"{stats.rate():.0f}/s  rejects {rejects}  counter gaps {stats.counter_gaps} "
                f"lost {stats.frames_lost} repeats {stats.repeats}"
            )
            formats = self.formats[stats.name]
            values = [
                f"{signal} {formats[signal].text(value)}" for signal, value in stats.signals.items()
            ]
            out.extend(_wrap(values, width, indent="    ") if values else ["    (no valid frame)"])
        if self.unknown:
            ids = ", ".join(f"0x{i:X} x{n}" for i, n in self.unknown.most_common(6))
            out.append(f"not in the matrix: {sum(self.unknown.values())} frames ({ids})")
        label_width = max((len(signal) for _, signal in self.traces), default=0)
        out.append(f"traces (last {TRACE_SAMPLES} samples each; duties stand for the reference):")
        for (name, signal), trace in self.traces.items():
            fmt = self.formats[name][signal]
            head = f"  {signal:<{label_width}} "
            if not trace:
                out.append(f"{head}(no data)")
                continue
            low, high = min(trace), max(trace)
            tail = f" {fmt.text(trace[-1])} [{low:.{fmt.decimals}f}..{high:.{fmt.decimals}f}]"
            spark_width = max(width - len(head) - len(tail), 8)
            out.append(
                head + sparkline(trace, spark_width, BLOCKS if unicode else ASCII_LEVELS) + tail
            )
        return [line[:width] for line in out]


def sparkline(values: Iterable[float], width: int, levels: str = BLOCKS) -> str:
    """``values`` as at most ``width`` characters of ``levels``, one column per equal bucket.

    Each column shows its bucket's mean, scaled between the minimum and the maximum
    of all values (a flat trace sits on the lowest level).
    """
    data = list(values)
    if not data or width <= 0:
        return ""
    columns = min(width, len(data))
    low, high = min(data), max(data)
    span = high - low
    top = len(levels) - 1
    chars = []
    for column in range(columns):
        bucket = data[column * len(data) // columns : (column + 1) * len(data) // columns]
        mean = sum(bucket) / len(bucket)
        chars.append(levels[round((mean - low) / span * top) if span > 0 else 0])
    return "".join(chars)


def _signal_format(signal: Any) -> SignalFormat:
    """``signal`` is a cantools signal."""
    scale = abs(float(signal.scale or 1))
    decimals = max(0, -math.floor(math.log10(scale) + 1e-9)) if scale < 1 else 0
    choices = {int(k): str(v) for k, v in (signal.choices or {}).items()}
    return SignalFormat(signal.name, decimals, signal.unit or "", choices)


def _wrap(items: list[str], width: int, indent: str) -> list[str]:
    """``items`` two spaces apart on lines of at most ``width`` characters."""
    lines: list[str] = []
    line = indent
    for item in items:
        if line.strip() and len(line) + 2 + len(item) > width:
            lines.append(line)
            line = indent
        line += ("  " if line.strip() else "") + item
    lines.append(line)
    return lines
