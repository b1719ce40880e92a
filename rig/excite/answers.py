"""The TCU's answers on a bus, paired to the commands by tick: one helper for every sender.

In lockstep the TCU answers command k (``Cmd_Tick = k``) with the ``TCU_Pressure``
frame carrying ``Step_Tick = k`` (both modulo the signal's range). :class:`Answers`
receives frames, keeps the valid ``TCU_Pressure`` ones (E2E checked by the codec),
counts what it drops, and :meth:`Answers.wait` finds the answer to one step.
:class:`rig.excite.exciter.Exciter` and :class:`rig.control.loop.ControlLoop` both use it.
"""

from __future__ import annotations

import time

import can

from rig.codec import Codec
from rig.errors import BusError, E2EError
from rig.vocab import COMMAND, PRESSURE, TICK_SIGNALS, tick_modulus


class AnswerSkipped(Exception):
    """The TCU answered a later command in flight, but not the one waited for."""

    def __init__(self, answered: int) -> None:
        super().__init__(f"step {answered} answered first")
        self.answered = answered


class Answers:
    """Frames received on ``bus``, sorted into the TCU's valid answers and what is dropped.

    ``bad``: ``TCU_Pressure`` frames that failed their E2E check; ``foreign_commands``:
    ``HIL_DutyCmd`` frames received (never our own: the bus does not echo), i.e. another
    sender on the bus. :meth:`reset` zeroes both.
    """

    def __init__(self, bus: can.BusABC, codec: Codec) -> None:
        self.bus = bus
        self.codec = codec
        self.pressure_id = codec.frame_id(PRESSURE)
        self.command_id = codec.frame_id(COMMAND)
        self.modulus = tick_modulus(codec, PRESSURE)
        self.tick = TICK_SIGNALS[PRESSURE]
        self.bad = 0
        self.foreign_commands = 0

    def reset(self) -> None:
        self.bad = self.foreign_commands = 0

    def recv(self, timeout: float) -> can.Message | None:
        """One frame within ``timeout`` s (``None``: none); a failing bus is a :class:`BusError`."""
        try:
            return self.bus.recv(timeout)
        except (can.CanError, OSError) as exc:
            raise BusError(f"bus lost while receiving: {exc}") from exc

    def pressure(self, msg: can.Message) -> dict[str, float | int] | None:
        """The signals of a valid ``TCU_Pressure``; ``None`` for any other frame (counted)."""
        if msg.is_extended_id or msg.is_error_frame:
            return None
        if msg.arbitration_id != self.pressure_id:
            if msg.arbitration_id == self.command_id and msg.is_rx:
                self.foreign_commands += 1
            return None
        try:
            return self.codec.decode(msg).signals
        except E2EError:
            self.bad += 1
            return None

    def wait(self, step: int, deadline: float, in_flight: int = 1) -> dict[str, float | int] | None:
        """The signals of the valid answer to ``step``, or ``None`` once ``deadline`` passed.

        ``deadline`` is on :func:`time.monotonic`. Answers to other steps are skipped,
        except one to a later step of the ``in_flight`` commands sent from ``step`` on:
        the TCU answered that instead, so :class:`AnswerSkipped` (this step's command
        was lost or rejected).
        """
        expected = step % self.modulus
        while (remaining := deadline - time.monotonic()) > 0:
            msg = self.recv(remaining)
            if msg is None:
                return None
            signals = self.pressure(msg)
            if signals is None:
                continue
            ahead = (int(signals[self.tick]) - expected) % self.modulus
            if ahead == 0:
                return signals
            if ahead < in_flight:
                raise AnswerSkipped(step + ahead)
        return None
