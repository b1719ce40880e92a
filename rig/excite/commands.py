"""The commands on a bus: ``HIL_DutyCmd`` of step k, one helper for every sender.

:class:`Commands` encodes step k's duties with ``Cmd_Tick = k`` (modulo the signal's
range; the codec adds the E2E counter and CRC) and sends the frame. It is the
counterpart of :class:`rig.excite.answers.Answers`;
:class:`rig.excite.exciter.Exciter` and :class:`rig.control.loop.ControlLoop` both use it.
"""

from __future__ import annotations

import can

from rig.codec import Codec
from rig.errors import BusError
from rig.vocab import COMMAND, TICK_SIGNALS, tick_modulus


class Commands:
    """Sends ``HIL_DutyCmd`` frames on ``bus``, E2E protected by ``codec`` (its counter)."""

    def __init__(self, bus: can.BusABC, codec: Codec) -> None:
        self.bus = bus
        self.codec = codec
        self.modulus = tick_modulus(codec, COMMAND)
        self.tick = TICK_SIGNALS[COMMAND]

    def send(self, step: int, pcsv: float, sol: float) -> None:
        """Send step ``step``'s duties (%); a failing bus is a :class:`BusError` naming the step."""
        msg = self.codec.encode(
            COMMAND,
            {"PCSV_Duty": float(pcsv), "SOL_Duty": float(sol), self.tick: step % self.modulus},
        )
        try:
            self.bus.send(msg)
        except (can.CanError, OSError) as exc:
            raise BusError(f"bus lost while sending {COMMAND} step {step}: {exc}") from exc
