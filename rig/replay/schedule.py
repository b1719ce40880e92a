"""Turn recorded frames into an absolute playback schedule."""

from __future__ import annotations

import math
from collections.abc import Collection, Iterable, Iterator

import can

from rig.errors import LogFormatError

#: Without ``skip_gaps``, a jump between two frames longer than this (recorded seconds,
#: either way) is an error: a rig log is continuous traffic at 100 Hz, and waiting out a
#: broken timestamp (``10^7 s``) would look like a hang.
MAX_GAP_S = 60.0


def schedule(
    passes: Iterable[Iterable[can.Message]],
    *,
    speed: float = 1.0,
    skip_gaps: float | None = None,
    max_gap: float = MAX_GAP_S,
    arbitration_ids: Collection[int] | None = None,
    source: str = "log",
) -> Iterator[tuple[float, can.Message]]:
    """Yield ``(offset, message)`` for every frame to send.

    ``offset`` is the wall-clock time in seconds from the start of playback,
    ``(ts_i - ts_0) / speed`` on the recorded timestamps: each frame has its own
    absolute deadline, so waiting errors never accumulate.

    :param passes: one iterable of recorded frames per pass (``--loop``); each
        pass starts one mean frame interval after the previous pass ended.
    :param speed: playback speed factor (2.0 plays twice as fast).
    :param skip_gaps: idle gaps longer than this (recorded seconds) are
        shortened to it, and a timestamp that jumps back further than this is
        re-anchored right after the frame before it; ``None`` keeps every gap.
    :param max_gap: without ``skip_gaps``, a jump forward or back longer than this
        (recorded seconds) raises :class:`~rig.errors.LogFormatError`.
    :param arbitration_ids: play only frames with these ids; ``None`` plays all.
    :param source: the log's name in error messages.

    A non-finite timestamp raises :class:`~rig.errors.LogFormatError` naming
    ``source`` and the frame (numbered from 1 in the pass, every frame counted).
    """
    if speed <= 0:
        raise ValueError(f"speed must be positive, got {speed}")
    base = 0.0  # recorded-time origin of the current pass, after earlier passes
    for messages in passes:
        first_ts: float | None = None
        latest_ts = 0.0
        shift = 0.0  # recorded time taken out of the schedule (skipped gaps, re-anchored jumps)
        offset = 0.0
        count = 0
        for number, message in enumerate(messages, 1):
            ts = message.timestamp
            if not math.isfinite(ts):
                raise LogFormatError(f"{source}: frame {number}: timestamp {ts} is not finite")
            if arbitration_ids is not None and message.arbitration_id not in arbitration_ids:
                continue
            ts -= shift
            if first_ts is None:
                first_ts = latest_ts = ts
            gap = ts - latest_ts
            if skip_gaps is not None:
                if gap > skip_gaps:
                    shift += gap - skip_gaps
                    ts -= gap - skip_gaps
                elif gap < -skip_gaps:
                    shift += gap
                    ts -= gap
            elif abs(gap) > max_gap:
                raise LogFormatError(
                    f"{source}: frame {number}: timestamp jumps {gap:+.6g} s from the frames "
                    f"before it, more than the {max_gap:g} s replay waits out; pass --skip-gaps S "
                    "to shorten gaps to S seconds (or --max-gap S to wait them out)"
                )
            latest_ts = max(latest_ts, ts)
            # Out-of-order timestamps are sent at once, never before an earlier frame.
            offset = max(offset, ts - first_ts)
            count += 1
            yield (base + offset) / speed, message
        if count == 0:
            return
        mean_interval = offset / (count - 1) if count > 1 else 0.0
        base += offset + mean_interval
