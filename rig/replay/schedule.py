"""Turn recorded frames into an absolute playback schedule."""

from __future__ import annotations

from collections.abc import Collection, Iterable, Iterator

import can


def schedule(
    passes: Iterable[Iterable[can.Message]],
    *,
    speed: float = 1.0,
    skip_gaps: float | None = None,
    arbitration_ids: Collection[int] | None = None,
) -> Iterator[tuple[float, can.Message]]:
    """Yield ``(offset, message)`` for every frame to send.

    ``offset`` is the wall-clock time in seconds from the start of playback,
    ``(ts_i - ts_0) / speed`` on the recorded timestamps: each frame has its own
    absolute deadline, so waiting errors never accumulate.

    :param passes: one iterable of recorded frames per pass (``--loop``); each
        pass starts one mean frame interval after the previous pass ended.
    :param speed: playback speed factor (2.0 plays twice as fast).
    :param skip_gaps: idle gaps longer than this (recorded seconds) are
        shortened to it; ``None`` keeps every gap.
    :param arbitration_ids: play only frames with these ids; ``None`` plays all.
    """
    if speed <= 0:
        raise ValueError(f"speed must be positive, got {speed}")
    base = 0.0  # recorded-time origin of the current pass, after earlier passes
    for messages in passes:
        first_ts: float | None = None
        latest_ts = 0.0
        skipped = 0.0
        offset = 0.0
        count = 0
        for message in messages:
            if arbitration_ids is not None and message.arbitration_id not in arbitration_ids:
                continue
            ts = message.timestamp
            if first_ts is None:
                first_ts = latest_ts = ts
            gap = ts - latest_ts
            if skip_gaps is not None and gap > skip_gaps:
                skipped += gap - skip_gaps
            latest_ts = max(latest_ts, ts)
            # Out-of-order timestamps are sent at once, never before an earlier frame.
            offset = max(offset, ts - first_ts - skipped)
            count += 1
            yield (base + offset) / speed, message
        if count == 0:
            return
        mean_interval = offset / (count - 1) if count > 1 else 0.0
        base += offset + mean_interval
