"""The experiment sender :class:`Exciter` (see :mod:`rig.excite`)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import can
from tqdm import tqdm

from rig.codec import Codec
from rig.errors import ExperimentError
from rig.excite import DEFAULT_WINDOW
from rig.excite.answers import Answers, AnswerSkipped
from rig.excite.commands import Commands
from rig.tcu.clock import DeadlineSchedule, JitterStats, JitterSummary
from rig.vocab import (
    CLOCKS,
    CMD_STATS,
    COMMAND,
    PRESSURE,
    STATUS,
    STEP_S,
    Clock,
)


@dataclass
class ExciteResult:
    """What one experiment sent and got back."""

    name: str
    clock: Clock
    steps: int
    answers: int
    bad_answers: int
    wall_s: float
    send_jitter: JitterSummary | None = None
    #: ``HIL_DutyCmd`` frames seen on the bus during the run: another sender is on it.
    foreign_commands: int = 0

    @property
    def simulated_s(self) -> float:
        return self.steps * STEP_S

    @property
    def speed(self) -> float:
        """Simulated seconds per wall second."""
        return self.simulated_s / self.wall_s if self.wall_s > 0 else float("inf")

    def __str__(self) -> str:
        text = (
            f"{self.name}: {self.steps} steps ({self.simulated_s:.2f} s) "
            f"in {self.wall_s:.2f} s wall "
            f"({self.speed:.1f}x real time, {self.clock}), {self.answers} TCU_Pressure answers"
        )
        if self.bad_answers:
            text += f", {self.bad_answers} answers failed their E2E check"
        if self.send_jitter is not None:
            text += f"; send {self.send_jitter}"
        if self.foreign_commands:
            text += f"; {another_sender(self.foreign_commands)}"
        return text


def another_sender(frames: int) -> str:
    """What ``frames`` foreign ``HIL_DutyCmd`` frames on the bus mean, for an error or a summary."""
    return (
        f"another sender is on the bus ({frames} {COMMAND} frames not sent by this run): "
        "is a second campaign, demo or rig excite using the same bus?"
    )


class Exciter:
    """Sends profiles on ``bus``; one instance keeps one E2E counter sequence."""

    def __init__(self, bus: can.BusABC, codec: Codec | None = None) -> None:
        self.bus = bus
        self.codec = codec or Codec()
        self.answers = Answers(bus, self.codec)
        self.commands = Commands(bus, self.codec)
        self.tcu_ids = {self.codec.frame_id(name) for name in (PRESSURE, STATUS, CMD_STATS)}

    def run(
        self,
        profile,
        clock: Clock | str = Clock.LOCKSTEP,
        timeout_s: float = 1.0,
        window: int = DEFAULT_WINDOW,
        progress: bool | None = None,
        should_stop: Callable[[], bool] | None = None,
    ) -> ExciteResult:
        """Send every step of ``profile``; raise :class:`ExperimentError` on a missing answer.

        ``window``: lockstep only, the most commands sent ahead of their answers.
        ``progress``: show a tqdm bar on stderr (``None``: only on a terminal).
        ``should_stop``: polled every step; when it returns true the run raises
        :class:`KeyboardInterrupt`.
        """
        if clock not in CLOCKS:
            raise ValueError(f"clock must be one of {CLOCKS}, not {clock!r}")
        if window < 1:
            raise ValueError(f"window must be at least 1, not {window}")
        steps = len(profile.t)
        self.answers.reset()
        disable = None if progress is None else not progress
        bar = tqdm(total=steps, desc=profile.name, unit="step", disable=disable, mininterval=0.5)
        try:
            if clock == Clock.LOCKSTEP:
                return self._lockstep(profile, timeout_s, window, bar, should_stop)
            return self._realtime(profile, bar, should_stop)
        finally:
            bar.close()

    def drain(self) -> int:
        """Discard the frames already received; returns how many."""
        count = 0
        while self.answers.recv(0.0) is not None:
            count += 1
        return count

    def wait_for_tcu(self, timeout_s: float) -> None:
        """Block until a frame from the TCU (status or pressure) arrives on the bus."""
        deadline = time.monotonic() + timeout_s
        while (remaining := deadline - time.monotonic()) > 0:
            msg = self.answers.recv(remaining)
            if msg is not None and msg.arbitration_id in self.tcu_ids and not msg.is_extended_id:
                return
        raise ExperimentError(f"no frame from the TCU on the bus within {timeout_s:g} s")

    # -- clocks ---------------------------------------------------------------------

    @property
    def foreign_commands(self) -> int:
        """``HIL_DutyCmd`` frames from another sender seen during the last run."""
        return self.answers.foreign_commands

    def _why(self, otherwise: str) -> str:
        return another_sender(self.foreign_commands) if self.foreign_commands else otherwise

    def _lockstep(
        self, profile, timeout_s: float, window: int, bar: tqdm, should_stop
    ) -> ExciteResult:
        steps = len(profile.t)
        answered = sent = 0
        start = time.perf_counter()
        progress_at = time.monotonic()
        while answered < steps:
            if should_stop is not None and should_stop():
                raise KeyboardInterrupt
            while sent < steps and sent - answered < window:
                self.commands.send(sent, profile.pcsv_duty[sent], profile.sol_duty[sent])
                sent += 1
            try:
                answer = self.answers.wait(answered, progress_at + timeout_s, sent - answered)
            except AnswerSkipped as skipped:
                raise ExperimentError(
                    f"{profile.name}: the TCU answered step {skipped.answered} but not step "
                    f"{answered}: " + self._why("it rejected that command (see its TCU_CmdStats)")
                ) from None
            if answer is None:
                raise ExperimentError(
                    f"{profile.name}: no {PRESSURE} answer to step {answered} within "
                    f"{timeout_s:g} s: " + self._why("is rig tcu running with --clock lockstep?")
                )
            answered += 1
            progress_at = time.monotonic()
            bar.update()
        return ExciteResult(
            profile.name,
            Clock.LOCKSTEP,
            steps,
            answered,
            self.answers.bad,
            time.perf_counter() - start,
            foreign_commands=self.foreign_commands,
        )

    def _realtime(self, profile, bar: tqdm, should_stop) -> ExciteResult:
        steps = len(profile.t)
        answered = 0
        jitter = JitterStats(STEP_S)
        schedule = DeadlineSchedule(STEP_S, max_catch_up=steps)
        start = time.perf_counter()

        def take(msg: can.Message | None) -> None:
            nonlocal answered
            if msg is not None and self.answers.pressure(msg) is not None:
                answered += 1

        for k in range(steps):
            if should_stop is not None and should_stop():
                raise KeyboardInterrupt
            lateness, _ = schedule.wait()
            jitter.add(lateness)
            self.commands.send(k, profile.pcsv_duty[k], profile.sol_duty[k])
            bar.update()
            while (msg := self.answers.recv(0.0)) is not None:
                take(msg)
        # the answers to the last steps are still on their way
        settle = time.monotonic() + 5 * STEP_S
        while (remaining := settle - time.monotonic()) > 0:
            take(self.answers.recv(remaining))
        return ExciteResult(
            profile.name,
            Clock.REALTIME,
            steps,
            answered,
            self.answers.bad,
            time.perf_counter() - start,
            jitter.summary(),
            foreign_commands=self.foreign_commands,
        )
