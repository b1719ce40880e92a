"""The rig's vocabulary: message names, the TCU step, and the kinds every package shares.

Every module that names a matrix message, the 10 ms step, a clock, a record, a
model or a preset takes it from here. Tick widths are not constants: they are
read from the CAN matrix (:func:`tick_modulus`), so a DBC with wider ticks needs
no code change. The kinds are ``str`` enums, so their values are what files,
flags and model headers hold.
"""

from __future__ import annotations

from enum import Enum
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rig.codec import Codec

#: Host -> TCU: PCSV and SOL duties, one per step.
COMMAND = "HIL_DutyCmd"
#: TCU -> host: line and clutch pressure, one per step.
PRESSURE = "TCU_Pressure"
#: TCU -> host, every :data:`STATUS_EVERY` steps: mode, oil temperature, timing.
STATUS = "TCU_Status"
#: TCU -> host, with ``TCU_Status``: command counts by outcome.
CMD_STATS = "TCU_CmdStats"
#: Observer -> bus: the predicted pressure, one per ``TCU_Pressure``.
OBSERVED = "OBS_Pressure"
#: Observer -> bus, every second: validity, counts, latency.
OBS_STATUS = "OBS_Status"
#: Observer -> bus, one per ``OBS_Pressure``: the diagnosis (detected, class, confidence).
OBS_FAULT = "OBS_Fault"
#: Host -> TCU, on event (``rig fault``): inject or clear a fault.
FAULT_COMMAND = "HIL_FaultCmd"
#: TCU -> host, with ``TCU_Status``: active faults and fault-command counts.
FAULT_STATUS = "TCU_FaultStatus"

#: The signal that numbers each message's steps (wrapping, width from the DBC).
TICK_SIGNALS = {COMMAND: "Cmd_Tick", PRESSURE: "Step_Tick", OBSERVED: "Step_Tick"}

#: TCU step (s): one plant step, one ``HIL_DutyCmd`` and one ``TCU_Pressure`` frame.
STEP_S = 0.01
#: ``TCU_Status`` and ``TCU_CmdStats`` are sent every this many steps (100 ms).
STATUS_EVERY = 10


class Clock(str, Enum):
    """How the TCU and the sender pace steps: as fast as answers come, or at 100 Hz."""

    LOCKSTEP = "lockstep"
    REALTIME = "realtime"

    def __str__(self) -> str:
        return self.value


#: Clock names, for ``choices=`` of command-line flags.
CLOCKS = tuple(c.value for c in Clock)


class RecordKind(str, Enum):
    """What a recorded experiment excites: PCSV only (SOL held), SOL only (PCSV held), or both."""

    MPC = "mpc"
    APC = "apc"
    COMBINED = "combined"

    def __str__(self) -> str:
        return self.value


class ModelKind(str, Enum):
    """A model file's kind: the MPC or APC network, or the gated combined model."""

    MPC = "mpc"
    APC = "apc"
    COMBINED = "combined"

    def __str__(self) -> str:
        return self.value


#: The combined model's part on both duties (stored under this prefix in its model file).
COUPLED_PART = "coupled"


class PresetName(str, Enum):
    """The presets: the paper's two training sets, ``combined-id``, validations 1-5, and the
    three APRBS training sets that cover the operating envelope (beyond the paper).

    Declaration order is campaign order: the paper's training sets, validations 1-5, then the
    APRBS training sets (last, so that the paper's eight keep their campaign seeds).
    """

    MPC_ID = "mpc-id"
    APC_ID = "apc-id"
    COMBINED_ID = "combined-id"
    MPC_SLOW = "mpc-slow"
    MPC_STEP = "mpc-step"
    APC_SLOW = "apc-slow"
    APC_STEP = "apc-step"
    COMBINED = "combined"
    APRBS_MPC_ID = "aprbs-mpc-id"
    APRBS_APC_ID = "aprbs-apc-id"
    APRBS_ID = "aprbs-id"

    def __str__(self) -> str:
        return self.value


#: Campaign order: every preset (:class:`PresetName`).
CAMPAIGN_ORDER = tuple(p.value for p in PresetName)
#: The paper's Table order: MPC training and validations, APC ones, then validation 5.
PAPER_ORDER = ("mpc-id", "mpc-slow", "mpc-step", "apc-id", "apc-slow", "apc-step", "combined")


def signal_modulus(codec: Codec, message: str, signal: str) -> int:
    """``2 ** length`` of a wrapping unsigned signal of the CAN matrix."""
    return 1 << codec.message(message).get_signal_by_name(signal).length


def tick_modulus(codec: Codec, message: str) -> int:
    """Where the step counter of ``message`` wraps (65536 for the shipped matrix)."""
    return signal_modulus(codec, message, TICK_SIGNALS[message])
