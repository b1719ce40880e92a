"""Drive a :class:`~rig.tcu.core.TcuCore` from the bus: realtime or lockstep clock.

``realtime``: a receive thread keeps the newest valid command; the main thread
steps the plant on absolute 10 ms deadlines and applies the failsafe duties when
no valid command came for the timeout. The plant runs from power-up, settled at
PCSV 10 %, SOL 0 %. ``lockstep``: one thread; every valid command advances the
plant exactly one step and is answered at once (``Step_Tick`` = the command's
``Cmd_Tick``). The plant is settled at the first command's duties, so a lockstep
experiment reproduces ``rig simulate`` of the same profile and seed.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import can

from rig.errors import BusError
from rig.tcu.clock import DeadlineSchedule, JitterStats, JitterSummary
from rig.tcu.core import Command, CommandStats, TcuCore
from rig.vocab import CLOCKS, STEP_S, Clock

#: How often blocking receives wake up to notice a stop request (s).
POLL_S = 0.1


@dataclass
class TcuSummary:
    """How a TCU run went: steps, failsafe and clamped steps, commands, step jitter (realtime)."""

    clock: Clock
    steps: int
    failsafe_steps: int
    stats: CommandStats
    jitter: JitterSummary | None
    clamped_steps: int = 0

    def __str__(self) -> str:
        lines = [
            f"rig tcu: {self.steps} steps ({self.steps * STEP_S:.2f} s plant time, {self.clock}), "
            f"{self.failsafe_steps} in failsafe, {self.clamped_steps} with a pressure clamped "
            "to its transducer's span",
            f"rig tcu: {self.stats}",
        ]
        if self.jitter is not None:
            lines.append(f"rig tcu: {self.jitter}")
        return "\n".join(lines)


class TcuRunner:
    """Runs the TCU on ``bus`` until :meth:`stop` is called or the bus is lost."""

    def __init__(self, bus: can.BusABC, core: TcuCore) -> None:
        if core.config.clock not in CLOCKS:
            raise ValueError(f"clock must be one of {CLOCKS}, not {core.config.clock!r}")
        self.bus = bus
        self.core = core
        self.clock = Clock(core.config.clock)
        self.jitter = JitterStats(STEP_S)
        self.failsafe_steps = 0
        self._stop = threading.Event()
        self._bus_error: BaseException | None = None
        self._lock = threading.Lock()
        self._latest: Command | None = None

    def stop(self) -> None:
        self._stop.set()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def summary(self) -> TcuSummary:
        return TcuSummary(
            clock=self.clock,
            steps=self.core.steps,
            failsafe_steps=self.failsafe_steps,
            stats=self.core.stats,
            jitter=self.jitter.summary() if self.clock == Clock.REALTIME else None,
            clamped_steps=self.core.clamped_steps,
        )

    def announce(self) -> None:
        """Send the power-up ``TCU_Status`` and ``TCU_CmdStats`` (plant time 0).

        Seeing them tells a host that the TCU is on the bus and receiving: it sends
        them once its bus is open.
        """
        self._send(self.core.status_frames(0.0, 0))

    def run(self) -> TcuSummary:
        """Run until :meth:`stop`; raises :class:`BusError` when the bus is lost."""
        if self.clock == Clock.LOCKSTEP:
            self._run_lockstep()
        else:
            self._run_realtime()
        return self.summary()

    # -- bus access -----------------------------------------------------------------

    def _recv(self, timeout: float) -> can.Message | None:
        try:
            return self.bus.recv(timeout)
        except (can.CanError, OSError) as exc:
            raise BusError(f"bus lost while receiving: {exc}") from exc

    def _send(self, frames: list[can.Message]) -> None:
        for frame in frames:
            try:
                self.bus.send(frame)
            except (can.CanError, OSError) as exc:
                raise BusError(
                    f"bus lost while sending frame 0x{frame.arbitration_id:03X}: {exc}"
                ) from exc

    # -- lockstep -------------------------------------------------------------------

    def _run_lockstep(self) -> None:
        core = self.core
        while not self._stop.is_set():
            msg = self._recv(POLL_S)
            if msg is None:
                continue
            command = core.receive(msg, time.monotonic())
            if command is None:
                continue
            if core.steps == 0:
                # settled at the first command, as `rig simulate` starts: a lockstep run
                # reproduces the offline simulation with the same seed
                core.plant.reset(command.pcsv_duty, command.sol_duty)
            self._send(core.step(command, step_tick=command.tick).frames)

    # -- realtime -------------------------------------------------------------------

    def _receive_loop(self) -> None:
        core = self.core
        try:
            while not self._stop.is_set():
                msg = self._recv(POLL_S)
                if msg is None:
                    continue
                with self._lock:
                    command = core.receive(msg, time.monotonic())
                    if command is not None:
                        self._latest = command
        except BaseException as exc:
            self._bus_error = exc
            self._stop.set()

    def _run_realtime(self) -> None:
        core = self.core
        receiver = threading.Thread(target=self._receive_loop, name="tcu-receive", daemon=True)
        receiver.start()
        schedule = DeadlineSchedule(STEP_S)
        try:
            while not self._stop.is_set():
                lateness, skipped = schedule.wait(self._stop.is_set)
                if self._stop.is_set():
                    break
                self.jitter.add(lateness)
                self.jitter.add_overruns(skipped)
                with self._lock:
                    now = time.monotonic()
                    command = None if core.command_timed_out(now) else self._latest
                    result = core.step(
                        command,
                        jitter_p99_s=self.jitter.recent_p99_s(),
                        overruns=self.jitter.overruns,
                    )
                if command is None:
                    self.failsafe_steps += 1
                self._send(result.frames)
        finally:
            self._stop.set()
            receiver.join(timeout=2 * POLL_S + 1.0)
        if self._bus_error is not None:
            raise self._bus_error
