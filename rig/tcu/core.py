"""The emulated TCU's logic, without a bus or a clock.

:class:`TcuCore` checks each incoming ``HIL_DutyCmd`` (E2E CRC, DLC, range,
counter), keeps the last valid command, runs one plant step on request and builds
the frames the TCU sends. The runners in :mod:`rig.tcu.runner` drive it from a
realtime schedule or in lockstep with the commands.

Counter policy (AUTOSAR E2E profile 2 receiver):

* a *repeated* counter is a stale or duplicated frame: rejected, not applied;
* a *skipped* counter means frames were lost in between, but this frame passed
  its CRC and range checks and carries the newest duties, so it is **applied**
  (holding the older duties instead would only add a second fault), and the gap is
  counted in ``Rej_Counter`` and flagged with ``Cmd_Rejected``;
* after a command timeout the receiver re-synchronises: the next valid frame is
  accepted whatever its counter (a restarted sender starts again at 0).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import can

from rig.codec import Codec, CounterCheck
from rig.errors import E2EError

COMMAND = "HIL_DutyCmd"
PRESSURE = "TCU_Pressure"
STATUS = "TCU_Status"
CMD_STATS = "TCU_CmdStats"
#: TCU step (s): one plant step and one ``TCU_Pressure`` frame.
STEP_S = 0.01
#: ``TCU_Status`` and ``TCU_CmdStats`` are sent every this many steps (100 ms).
STATUS_EVERY = 10


@dataclass
class CommandStats:
    """Commands seen by the TCU, by outcome. ``skipped`` is part of ``rej_counter``."""

    accepted: int = 0
    rej_crc: int = 0
    rej_counter: int = 0
    rej_dlc: int = 0
    rej_range: int = 0
    repeated: int = 0
    skipped: int = 0
    other_frames: int = 0

    def count_reject(self, reason: str) -> None:
        if reason == "crc":
            self.rej_crc += 1
        elif reason == "range":
            self.rej_range += 1
        elif reason == "counter":
            self.rej_counter += 1
        else:  # "dlc", and "unknown" (a frame on the command id the DBC cannot decode)
            self.rej_dlc += 1

    @property
    def rejected(self) -> int:
        return self.rej_crc + self.rej_dlc + self.rej_range + self.repeated

    def __str__(self) -> str:
        return (
            f"commands accepted {self.accepted}, rejected {self.rejected} "
            f"(crc {self.rej_crc}, dlc {self.rej_dlc}, range {self.rej_range}, "
            f"counter repeated {self.repeated}), counter gaps {self.skipped} (applied), "
            f"other frames {self.other_frames}"
        )


@dataclass
class Command:
    """A valid command: duties in percent and the sender's step index."""

    pcsv_duty: float
    sol_duty: float
    tick: int
    received_at: float


@dataclass
class TcuConfig:
    """``clock``: ``realtime`` or ``lockstep`` (reported in ``TCU_Status.Clock_Mode``)."""

    clock: str = "realtime"
    failsafe_pcsv: float = 10.0
    failsafe_sol: float = 0.0
    timeout_s: float = 0.050
    oil_temp_c: float = 40.0


@dataclass
class StepResult:
    """What one plant step produced: the frames to send, in order."""

    frames: list[can.Message] = field(default_factory=list)
    p_line: float = 0.0
    p_eff: float = 0.0


class TcuCore:
    """Command checks, failsafe and frame building around one :class:`rig.plant.Plant`."""

    def __init__(self, plant, config: TcuConfig, codec: Codec | None = None) -> None:
        self.plant = plant
        self.config = config
        self.codec = codec or Codec()
        self.command_id = self.codec.frame_id(COMMAND)
        self.stats = CommandStats()
        self.steps = 0
        self.last_command: Command | None = None
        self.failsafe = True
        self._counter_check = CounterCheck()
        self._rejected_since_step = False

    # -- commands -------------------------------------------------------------------

    def receive(self, msg: can.Message, now: float) -> Command | None:
        """Check one received frame; return the command if it is valid and applied."""
        if msg.arbitration_id != self.command_id or msg.is_extended_id or msg.is_error_frame:
            self.stats.other_frames += 1
            return None
        if (
            self.last_command is not None
            and now - self.last_command.received_at > self.config.timeout_s
        ):
            self._counter_check.reset()  # re-synchronise after a command timeout
        try:
            frame = self.codec.decode(msg)
            verdict = self._counter_check.check(frame)
        except E2EError as exc:
            self.stats.count_reject(exc.reason)
            self._rejected_since_step = True
            return None
        if verdict == "repeated":
            self.stats.rej_counter += 1
            self.stats.repeated += 1
            self._rejected_since_step = True
            return None
        if verdict == "skipped":
            self.stats.rej_counter += 1
            self.stats.skipped += 1
            self._rejected_since_step = True
        self.stats.accepted += 1
        signals = frame.signals
        command = Command(
            pcsv_duty=float(signals["PCSV_Duty"]),
            sol_duty=float(signals["SOL_Duty"]),
            tick=int(signals["Cmd_Tick"]),
            received_at=now,
        )
        self.last_command = command
        return command

    def command_timed_out(self, now: float) -> bool:
        return (
            self.last_command is None or now - self.last_command.received_at > self.config.timeout_s
        )

    # -- steps ----------------------------------------------------------------------

    def step(
        self,
        command: Command | None,
        step_tick: int | None = None,
        jitter_p99_s: float = 0.0,
        overruns: int = 0,
    ) -> StepResult:
        """Advance the plant one step with ``command`` (``None``: failsafe duties).

        ``step_tick`` is the tick carried by ``TCU_Pressure`` (lockstep: the command's
        ``Cmd_Tick``; realtime: the TCU's own step count).
        """
        self.failsafe = command is None
        if command is None:
            pcsv, sol = self.config.failsafe_pcsv, self.config.failsafe_sol
        else:
            pcsv, sol = command.pcsv_duty, command.sol_duty
        p_line, p_eff = self.plant.step(pcsv, sol)
        self.steps += 1
        tick = self.steps - 1 if step_tick is None else step_tick
        frames = [
            self.codec.encode(
                PRESSURE,
                {
                    "P_Eff": p_eff,
                    "P_Line": p_line,
                    "Step_Tick": tick,
                    "Cmd_Timeout": int(self.failsafe),
                    "Failsafe_Active": int(self.failsafe),
                    "Cmd_Rejected": int(self._rejected_since_step),
                },
            )
        ]
        self._rejected_since_step = False
        if self.steps % STATUS_EVERY == 0:
            frames.extend(self.status_frames(jitter_p99_s, overruns))
        return StepResult(frames=frames, p_line=p_line, p_eff=p_eff)

    def status_frames(self, jitter_p99_s: float, overruns: int) -> list[can.Message]:
        """``TCU_Status`` and ``TCU_CmdStats``; the codec wraps the counts and saturates the jitter."""
        stats = self.stats
        return [
            self.codec.encode(
                STATUS,
                {
                    "Clock_Mode": int(self.config.clock == "lockstep"),
                    "Plant_Time": self.steps * STEP_S,
                    "Oil_Temp": self.config.oil_temp_c,
                    "Jitter_P99": 1e3 * jitter_p99_s,
                    "Step_Overruns": overruns,
                },
            ),
            self.codec.encode(
                CMD_STATS,
                {
                    "Cmd_Accepted": stats.accepted,
                    "Rej_CRC": stats.rej_crc,
                    "Rej_Counter": stats.rej_counter,
                    "Rej_DLC": stats.rej_dlc,
                    "Rej_Range": stats.rej_range,
                },
            ),
        ]


def signal_modulus(codec: Codec, message: str, signal: str) -> int:
    """``2 ** length`` of a wrapping unsigned signal (``Cmd_Tick``, ``Step_Tick``)."""
    return 1 << codec.db.get_message_by_name(message).get_signal_by_name(signal).length
