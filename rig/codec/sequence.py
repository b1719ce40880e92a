"""Receiver-side continuity: the E2E 4-bit counters and the wrapping tick/count signals."""

from __future__ import annotations

from rig.codec.codec import COUNTER_MODULUS, Frame

OK, REPEATED, SKIPPED, JUMPED = "ok", "repeated", "skipped", "jumped"


class CounterCheck:
    """Checks the E2E profile 2 counter of each message against the previous frame of that message.

    ``check(frame)`` returns ``"ok"`` (the first frame of a message, or the
    counter advanced by one), ``"repeated"`` (same counter) or ``"skipped"``
    (``last_skipped`` frames are missing; the new counter becomes the
    reference). A loss of a multiple of 16 frames is invisible to a 4-bit
    counter; the step ticks catch it.

    With ``max_delta`` (AUTOSAR profile 2's MaxDeltaCounter, see
    :meth:`Codec.max_delta_counter`), a counter that advanced by more than it is
    ``"jumped"``: a stale, replayed or reordered frame. It does not become the
    reference, so the sender's next frame is checked against its last good one.
    """

    def __init__(self, max_delta: int | None = None) -> None:
        self._last: dict[str, int] = {}
        self.max_delta = COUNTER_MODULUS - 1 if max_delta is None else max_delta
        self.last_skipped = 0
        self.lost = 0
        self.counts = {OK: 0, REPEATED: 0, SKIPPED: 0, JUMPED: 0}

    def check(self, frame: Frame) -> str:
        """Classify ``frame.counter`` for message ``frame.name``."""
        return self.check_counter(frame.name, frame.counter)

    def check_counter(self, name: str, counter: int) -> str:
        """Classify ``counter`` for message ``name`` and count it; it becomes the reference
        unless it ``"jumped"``."""
        result = self.classify(name, counter)
        self.last_skipped = 0
        if result != JUMPED:
            if result == SKIPPED:
                self.last_skipped = (counter - self._last[name]) % COUNTER_MODULUS - 1
                self.lost += self.last_skipped
            self._last[name] = counter
        self.counts[result] += 1
        return result

    def classify(self, name: str, counter: int) -> str:
        """What :meth:`check_counter` would return, without counting or moving the reference."""
        last = self._last.get(name)
        delta = 1 if last is None else (counter - last) % COUNTER_MODULUS
        if delta > self.max_delta:
            return JUMPED
        if delta == 1:  # also the first frame of a message
            return OK
        return REPEATED if delta == 0 else SKIPPED

    def reset(self, name: str | None = None) -> None:
        """Forget the reference counter of ``name`` (or of every message)."""
        if name is None:
            self._last.clear()
        else:
            self._last.pop(name, None)


class Unwrapper:
    """Turns a wrapping unsigned counter (``Step_Tick``, ``Cmd_Tick``, statistics) into a count.

    ``unwrap(raw)`` returns ``n`` with ``n % 2**bits == raw``, choosing the
    smallest forward step from the previous value: ``n += (raw - n) % 2**bits``.
    The first value is returned as is.
    """

    def __init__(self, bits: int = 16) -> None:
        self.modulus = 1 << bits
        self.value: int | None = None

    def unwrap(self, raw: int) -> int:
        """The unwrapped count for the next raw value."""
        raw = int(raw)
        if self.value is None:
            self.value = raw
        else:
            self.value += (raw - self.value) % self.modulus
        return self.value
