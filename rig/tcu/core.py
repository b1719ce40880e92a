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
* a counter that jumped by more than the DBC's ``E2E_MaxDeltaCounter`` (5 for
  ``HIL_DutyCmd``) is a stale, replayed or reordered frame: rejected, not applied
  (counted in ``Rej_Counter`` and ``jumped``); the last good counter stays the
  reference;
* a ``Cmd_Tick`` that is not after the last applied command's tick (the same tick,
  or up to half the tick range behind) would step the plant again on old duties:
  rejected (``Rej_Counter`` and ``stale``), unless it is tick 0 with the next counter
  (the sender starts a new experiment and numbers it from 0 again);
* after a command timeout the receiver re-synchronises: the next valid frame is
  accepted whatever its counter and tick (a restarted sender starts again at 0).

Faults (:mod:`rig.faults`): every step runs through the core's
:class:`~rig.faults.injector.FaultInjector` (physical faults set the plant's parameters
before the step, sensor faults change ``P_Eff`` before the clamp, bus faults change the
``TCU_Pressure`` frames sent); ``HIL_FaultCmd`` frames schedule faults at run time and
``TCU_FaultStatus`` reports the active faults with ``TCU_Status``.

Pressures beyond their transducer's span, the ``P_Line``/``P_Eff`` signal range of
the DBC, are sent clamped to it, as a real transducer saturates; such steps are
counted (``clamped_steps``) and flagged by ``TCU_Status.Sensor_Clamped``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import can

from rig.codec import Codec, CounterCheck
from rig.codec.sequence import JUMPED, OK, REPEATED, SKIPPED
from rig.errors import E2EError
from rig.faults.injector import FaultInjector

# CMD_STATS, COMMAND, PRESSURE, STATUS, STATUS_EVERY, STEP_S and signal_modulus are
# re-exported for modules that still import them from here (rig.campaign).
from rig.vocab import (
    CMD_STATS,
    COMMAND,
    FAULT_STATUS,
    PRESSURE,
    STATUS,
    STATUS_EVERY,
    STEP_S,
    TICK_SIGNALS,
    Clock,
    signal_modulus,
    tick_modulus,
)

__all__ = [
    "CMD_STATS",
    "COMMAND",
    "PRESSURE",
    "STATUS",
    "STATUS_EVERY",
    "STEP_S",
    "Command",
    "CommandStats",
    "StepResult",
    "TcuConfig",
    "TcuCore",
    "signal_modulus",
]


@dataclass
class CommandStats:
    """Commands seen by the TCU, by outcome.

    ``rej_counter`` (``TCU_CmdStats.Rej_Counter``) is ``repeated + jumped + stale +
    skipped``; all but ``skipped`` (a gap, applied) are rejected.
    """

    accepted: int = 0
    rej_crc: int = 0
    rej_counter: int = 0
    rej_dlc: int = 0
    rej_range: int = 0
    repeated: int = 0
    skipped: int = 0
    other_frames: int = 0
    jumped: int = 0
    stale: int = 0

    def count_reject(self, reason: str) -> None:
        """Count a command the codec refused, by its :class:`E2EError` reason."""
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
        """Commands not applied, every reason."""
        return self.rej_crc + self.rej_dlc + self.rej_range + self.rej_counter - self.skipped

    def __str__(self) -> str:
        return (
            f"commands accepted {self.accepted}, rejected {self.rejected} "
            f"(crc {self.rej_crc}, dlc {self.rej_dlc}, range {self.rej_range}, "
            f"counter repeated {self.repeated}, counter jumped {self.jumped}, "
            f"tick already answered {self.stale}), counter gaps {self.skipped} (applied), "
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
    """``clock``: realtime or lockstep (reported in ``TCU_Status.Clock_Mode``)."""

    clock: Clock = Clock.REALTIME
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

    def __init__(
        self,
        plant,
        config: TcuConfig,
        codec: Codec | None = None,
        faults: FaultInjector | None = None,
    ) -> None:
        self.plant = plant
        self.config = config
        self.codec = codec or Codec()
        self.faults = faults if faults is not None else FaultInjector(plant, self.codec)
        self.command_id = self.codec.frame_id(COMMAND)
        self.stats = CommandStats()
        self.steps = 0
        self.clamped_steps = 0
        self.last_command: Command | None = None
        self.failsafe = True
        self._counter_check = CounterCheck(self.codec.max_delta_counter(COMMAND))
        self._tick_modulus = tick_modulus(self.codec, COMMAND)
        self._tick_ref: int | None = None  # tick of the last applied command since a resync
        self._rejected_since_step = False
        self._clamped_since_status = False
        message = self.codec.message(PRESSURE)
        self._span = {
            name: (signal.minimum, signal.maximum)
            for name in ("P_Line", "P_Eff")
            for signal in [message.get_signal_by_name(name)]
        }

    # -- commands -------------------------------------------------------------------

    def receive(self, msg: can.Message, now: float) -> Command | None:
        """Check one received frame; return the command if it is valid and applied.

        A ``HIL_FaultCmd`` is handed to the fault injector (scheduled from the current step).
        """
        if msg.arbitration_id == self.faults.command_id and not msg.is_extended_id:
            self.faults.receive(msg, self.steps)
            return None
        if msg.arbitration_id != self.command_id or msg.is_extended_id or msg.is_error_frame:
            self.stats.other_frames += 1
            return None
        if (
            self.last_command is not None
            and now - self.last_command.received_at > self.config.timeout_s
        ):
            # re-synchronise after a command timeout
            self._counter_check.reset()
            self._tick_ref = None
        stats = self.stats
        try:
            frame = self.codec.decode(msg)
        except E2EError as exc:
            stats.count_reject(exc.reason)
            self._rejected_since_step = True
            return None
        tick = int(frame.signals[TICK_SIGNALS[COMMAND]])
        verdict = self._counter_check.classify(COMMAND, frame.counter)
        restart = tick == 0 and verdict == OK  # a new experiment from the same sender
        if verdict in (REPEATED, JUMPED) or (self._answered(tick) and not restart):
            stats.rej_counter += 1
            if verdict == REPEATED:
                stats.repeated += 1
            elif verdict == JUMPED:
                stats.jumped += 1
            else:
                stats.stale += 1
            self._rejected_since_step = True
            return None
        self._counter_check.check(frame)
        if verdict == SKIPPED:
            stats.rej_counter += 1
            stats.skipped += 1
            self._rejected_since_step = True
        stats.accepted += 1
        signals = frame.signals
        command = Command(
            pcsv_duty=float(signals["PCSV_Duty"]),
            sol_duty=float(signals["SOL_Duty"]),
            tick=tick,
            received_at=now,
        )
        self.last_command = command
        self._tick_ref = tick
        return command

    def _answered(self, tick: int) -> bool:
        """Whether ``tick`` is not after the last applied command's (same, or behind it)."""
        if self._tick_ref is None:
            return False
        ahead = (tick - self._tick_ref) % self._tick_modulus
        return ahead == 0 or ahead > self._tick_modulus // 2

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
        faults = self.faults
        faults.before_step(self.steps)
        p_line, p_eff = self.plant.step(pcsv, sol)
        p_line, p_eff = self._sensed(p_line, faults.sense(self.steps, p_eff))
        tick = self.steps if step_tick is None else step_tick
        faults.mark_sent(self.steps, tick)
        frames = faults.transmit(
            self.steps,
            self.codec.encode(
                PRESSURE,
                {
                    "P_Eff": p_eff,
                    "P_Line": p_line,
                    TICK_SIGNALS[PRESSURE]: tick,
                    "Cmd_Timeout": int(self.failsafe),
                    "Failsafe_Active": int(self.failsafe),
                    "Cmd_Rejected": int(self._rejected_since_step),
                },
            ),
        )
        self.steps += 1
        self._rejected_since_step = False
        if self.steps % STATUS_EVERY == 0:
            frames.extend(self.status_frames(jitter_p99_s, overruns))
        return StepResult(frames=frames, p_line=p_line, p_eff=p_eff)

    def _sensed(self, p_line: float, p_eff: float) -> tuple[float, float]:
        """The pressures as the transducers report them: clamped to their span."""
        (line_lo, line_hi), (eff_lo, eff_hi) = self._span["P_Line"], self._span["P_Eff"]
        if line_lo <= p_line <= line_hi and eff_lo <= p_eff <= eff_hi:
            return p_line, p_eff
        self.clamped_steps += 1
        self._clamped_since_status = True
        return min(max(p_line, line_lo), line_hi), min(max(p_eff, eff_lo), eff_hi)

    def status_frames(self, jitter_p99_s: float, overruns: int) -> list[can.Message]:
        """``TCU_Status``, ``TCU_CmdStats`` and ``TCU_FaultStatus``; the codec wraps counts and
        saturates the jitter."""
        stats = self.stats
        clamped, self._clamped_since_status = self._clamped_since_status, False
        return [
            self.codec.encode(
                STATUS,
                {
                    "Clock_Mode": int(self.config.clock == Clock.LOCKSTEP),
                    "Sensor_Clamped": int(clamped),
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
            self.codec.encode(FAULT_STATUS, self.faults.status_signals()),
        ]
