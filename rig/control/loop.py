"""The closed loop on the bus: :class:`ControlLoop` runs a reference with a controller.

Every step k the loop sends ``HIL_DutyCmd`` (``Cmd_Tick = k``), takes the feedback
of step k and asks the controller for step k + 1.

- ``lockstep``: the TCU answers each command with ``TCU_Pressure`` carrying
  ``Step_Tick == k`` (paired by :class:`rig.excite.answers.Answers`, as ``rig excite``
  pairs them); a closed loop has a window of one command, since command k + 1 depends
  on answer k. An answer that does not arrive within ``timeout_s`` (wall), or fails its
  E2E check, leaves step k without feedback.
- ``realtime``: commands go out on a drift-free 10 ms :class:`DeadlineSchedule`; the
  feedback is the newest valid ``TCU_Pressure`` received by then. A step whose
  command goes out a full period late (or is skipped) is a missed deadline.

Feedback (``sensor``: ``TCU_Pressure.P_Eff``; ``observer``: the model's free run on
the commanded duties, :class:`~rig.control.model.VirtualSensor`) is lost when no valid
``TCU_Pressure`` has arrived for :data:`FEEDBACK_TIMEOUT_S` (50 ms: five steps in
lockstep, wall time in realtime; in observer mode the TCU's frames are still the
sign of life of the unit under control). Then the loop commands the safe duty (SOL 0 %,
the clutch open; PCSV at the TCU's failsafe 10 %, full line pressure), says so on
stderr, counts the failsafe steps, and restarts the controller from the safe duty
when valid feedback returns. In lockstep the run stops with an error after
:data:`LOST_ABORT_STEPS` steps in a row without an answer.

PCSV follows the line-pressure rule (:meth:`ControlModel.line_pressure_duty`) on the
highest request of the coming :data:`~rig.control.controllers.PREVIEW` steps, so the
line pressure is up before the clutch asks for it.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np
from tqdm import tqdm

from rig.codec import Codec
from rig.control import FEEDBACKS
from rig.control.controllers import PREVIEW, Controller, Observation
from rig.control.model import SOL_LIMITS, ControlModel, VirtualSensor
from rig.control.reference import Reference
from rig.excite.answers import Answers
from rig.excite.commands import Commands
from rig.tcu.clock import DeadlineSchedule
from rig.tcu.core import TcuConfig
from rig.vocab import PRESSURE, STEP_S, TICK_SIGNALS, Clock

#: Feedback older than this is lost (s).
FEEDBACK_TIMEOUT_S = 0.050
#: Lockstep: steps in a row without an answer after which the run stops.
LOST_ABORT_STEPS = 20
#: The safe duty (%): the TCU's own failsafe duties (SOL 0 %: clutch open; PCSV 10 %).
SAFE_PCSV, SAFE_SOL = TcuConfig().failsafe_pcsv, TcuConfig().failsafe_sol


@dataclass
class ControlRun:
    """One closed-loop run: per-step arrays and counts (see :meth:`to_dict`)."""

    reference: Reference
    controller: str
    feedback: str
    clock: str
    p_ref: np.ndarray
    p_meas: np.ndarray  # TCU_Pressure.P_Eff of step k (NaN: none)
    p_feedback: np.ndarray  # what the controller was given for step k
    pcsv: np.ndarray  # duties applied at step k
    sol: np.ndarray
    failsafe: np.ndarray  # bool: step k commanded the safe duty
    compute_s: np.ndarray  # controller wall time for step k (NaN: not called)
    compute_cpu_s: np.ndarray  # controller CPU time (this thread) for step k
    missed_deadlines: int = 0
    bad_frames: int = 0
    lost_steps: int = 0
    failsafe_events: int = 0
    wall_s: float = 0.0
    aborted: str | None = None
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def failsafe_steps(self) -> int:
        return int(self.failsafe.sum())

    def to_dict(self, arrays: bool = True) -> dict[str, Any]:
        doc: dict[str, Any] = {
            "reference": self.reference.name,
            "reference_meta": self.reference.meta,
            "phases": [list(p) for p in self.reference.phases],
            "controller": self.controller,
            "feedback": self.feedback,
            "clock": self.clock,
            "steps": len(self.p_ref),
            "dt_s": STEP_S,
            "missed_deadlines": self.missed_deadlines,
            "bad_frames": self.bad_frames,
            "lost_steps": self.lost_steps,
            "failsafe_steps": self.failsafe_steps,
            "failsafe_events": self.failsafe_events,
            "wall_s": self.wall_s,
            "aborted": self.aborted,
            "settings": self.settings,
        }
        if arrays:
            doc["per_step"] = {
                name: [None if not np.isfinite(v) else round(float(v), 6) for v in values]
                for name, values in self.columns().items()
            }
        return doc

    def columns(self) -> dict[str, np.ndarray]:
        return {
            "t": self.reference.t,
            "p_ref": self.p_ref,
            "p_meas": self.p_meas,
            "p_feedback": self.p_feedback,
            "pcsv_duty": self.pcsv,
            "sol_duty": self.sol,
            "failsafe": self.failsafe.astype(float),
            "compute_ms": self.compute_s * 1e3,
            "compute_cpu_ms": self.compute_cpu_s * 1e3,
        }


class ControlLoop:
    """The closed loop on ``bus``; one instance keeps one E2E counter sequence."""

    def __init__(self, bus: can.BusABC, model: ControlModel, codec: Codec | None = None) -> None:
        self.bus = bus
        self.model = model
        self.codec = codec or Codec()
        self.answers = Answers(bus, self.codec)
        self.commands = Commands(bus, self.codec)

    def pcsv_plan(self, reference: Reference) -> np.ndarray:
        """PCSV duty per step: the line-pressure rule on the highest request coming up."""
        p = reference.p_ref
        ahead = np.array([p[k : k + PREVIEW + 1].max() for k in range(len(p))])
        levels = np.unique(np.round(ahead, 3))
        duty = {float(v): self.model.line_pressure_duty(float(v)) for v in levels}
        return np.array([duty[float(v)] for v in np.round(ahead, 3)])

    def run(
        self,
        reference: Reference,
        controller: Controller,
        feedback: str = "sensor",
        clock: str = Clock.LOCKSTEP,
        timeout_s: float = 1.0,
        progress: bool | None = None,
        should_stop: Callable[[], bool] | None = None,
        on_event: Callable[[str], None] | None = None,
    ) -> ControlRun:
        """Run ``reference`` with ``controller``; see the module doc.

        ``on_event`` gets each failsafe message (default: printed on stderr);
        ``should_stop`` is polled every step and ends the run early (``aborted``).
        """
        if feedback not in FEEDBACKS:
            raise ValueError(f"feedback must be one of {FEEDBACKS}, not {feedback!r}")
        if clock not in (Clock.LOCKSTEP, Clock.REALTIME):
            raise ValueError(f"unknown clock {clock!r}")
        n = len(reference)
        say = on_event or (lambda text: print(f"rig control: {text}", file=sys.stderr, flush=True))
        plan = self.pcsv_plan(reference)
        self.answers.reset()
        run = ControlRun(
            reference,
            controller.name,
            feedback,
            str(clock),
            reference.p_ref.copy(),
            np.full(n, np.nan),
            np.full(n, np.nan),
            np.zeros(n),
            np.zeros(n),
            np.zeros(n, dtype=bool),
            np.full(n, np.nan),
            np.full(n, np.nan),
        )
        run.settings = {
            "controller": controller.settings(),
            "feedback_timeout_s": FEEDBACK_TIMEOUT_S,
            "safe_duty_pct": {"pcsv": SAFE_PCSV, "sol": SAFE_SOL},
            "line_pressure_rule": "PCSV: the highest duty whose saturation level is the coming "
            "request's maximum plus the margin (ControlModel.line_pressure_duty)",
        }
        sensor = VirtualSensor(self.model) if feedback == "observer" else None
        sol_open = SOL_LIMITS[0]
        controller.prepare(reference.p_ref)
        controller.start(plan[0], sol_open, float(reference.p_ref[0]))
        if sensor is not None:
            sensor.start(plan[0], sol_open)
        pcsv_k, sol_k = float(plan[0]), sol_open
        in_failsafe = False
        bar = tqdm(
            total=n,
            desc=f"{reference.name} {controller.name}",
            unit="step",
            disable=(not sys.stderr.isatty()) if progress is None else not progress,
            mininterval=0.5,
        )
        schedule = DeadlineSchedule(STEP_S, max_catch_up=n) if clock == Clock.REALTIME else None
        last_valid_k, last_valid_t = -1, time.monotonic()
        lost_in_row = 0
        newest_tick = -1
        last_p = float(reference.p_ref[0])
        start_wall = time.perf_counter()
        try:
            for k in range(n):
                if should_stop is not None and should_stop():
                    run.aborted = "stopped"
                    break
                if schedule is not None:
                    lateness, skipped = schedule.wait()
                    if lateness >= STEP_S or skipped:
                        run.missed_deadlines += 1 + skipped
                self.commands.send(k, pcsv_k, sol_k)
                run.pcsv[k], run.sol[k], run.failsafe[k] = pcsv_k, sol_k, in_failsafe
                if schedule is None:
                    p = self._answer(k, timeout_s, run)
                    fresh = p is not None
                    lost_in_row = 0 if fresh else lost_in_row + 1
                    if lost_in_row >= LOST_ABORT_STEPS:
                        run.aborted = (
                            f"no {PRESSURE} answer to steps {k - LOST_ABORT_STEPS + 1}..{k} "
                            f"(timeout {timeout_s:g} s each): is rig tcu running with "
                            "--clock lockstep?"
                        )
                        say(f"stopping: {run.aborted}")
                        break
                    if fresh:
                        last_valid_k = k
                    # the next command goes out one step on: by then the feedback is that much older
                    lost = (k + 1 - last_valid_k) * STEP_S >= FEEDBACK_TIMEOUT_S - 1e-9
                else:
                    p, tick = self._newest()
                    if p is not None and tick != newest_tick:
                        newest_tick = tick
                        last_valid_t = time.monotonic()
                    lost = time.monotonic() + STEP_S - last_valid_t > FEEDBACK_TIMEOUT_S
                if p is not None:
                    run.p_meas[k] = last_p = p
                estimate = sensor.update(pcsv_k, sol_k) if sensor is not None else None
                if lost:
                    if not in_failsafe:
                        say(
                            f"step {k}: no valid {PRESSURE} for {FEEDBACK_TIMEOUT_S * 1e3:.0f} ms: "
                            f"safe duty SOL {SAFE_SOL:g} %, PCSV {SAFE_PCSV:g} %"
                        )
                        run.failsafe_events += 1
                    in_failsafe = True
                    pcsv_k, sol_k = SAFE_PCSV, SAFE_SOL
                else:
                    if in_failsafe:
                        say(f"step {k}: feedback back, control resumes")
                        in_failsafe = False
                        controller.start(float(plan[k]), sol_open, last_p)
                        if sensor is not None:
                            sensor.start(float(plan[k]), sol_open)
                        sol_k = sol_open
                    value = float(estimate) if estimate is not None else last_p
                    run.p_feedback[k] = value
                    obs = Observation(
                        pcsv=pcsv_k,
                        sol=sol_k,
                        pressure=value,
                        filtered=estimate is not None,
                        reference=reference.preview(k + 1, PREVIEW + 1),
                        pcsv_plan=plan[np.minimum(np.arange(k + 1, k + 1 + PREVIEW), n - 1)],
                        step=k,
                    )
                    began, began_cpu = time.perf_counter(), time.thread_time()
                    sol_k = controller.update(obs)
                    run.compute_s[k] = time.perf_counter() - began
                    run.compute_cpu_s[k] = time.thread_time() - began_cpu
                    pcsv_k = float(plan[min(k + 1, n - 1)])
                    if schedule is not None and time.monotonic() > schedule.deadline():
                        run.missed_deadlines += 1
                bar.update()
        except KeyboardInterrupt:
            run.aborted = "interrupted"
        finally:
            bar.close()
            run.wall_s = time.perf_counter() - start_wall
        if schedule is not None:
            self._settle()
        run.bad_frames = self.answers.bad
        return run

    # -- frames ---------------------------------------------------------------------

    def _answer(self, k: int, timeout_s: float, run: ControlRun) -> float | None:
        """Lockstep: ``P_Eff`` of the valid answer to step k, or ``None`` after ``timeout_s``."""
        answer = self.answers.wait(k, time.monotonic() + timeout_s)
        if answer is None:
            run.lost_steps += 1
            return None
        return float(answer["P_Eff"])

    def _newest(self) -> tuple[float | None, int]:
        """Realtime: ``(P_Eff, Step_Tick)`` of the newest valid ``TCU_Pressure`` received so far
        (``(None, -1)``: none new)."""
        newest = None
        while (msg := self.answers.recv(0.0)) is not None:
            newest = self.answers.pressure(msg) or newest
        if newest is None:
            return None, -1
        return float(newest["P_Eff"]), int(newest[TICK_SIGNALS[PRESSURE]])

    def _settle(self) -> None:
        """Realtime: take the answers still on their way, so they are not left in the inbox."""
        settle = time.monotonic() + 5 * STEP_S
        while (remaining := settle - time.monotonic()) > 0:
            if (msg := self.answers.recv(remaining)) is not None:
                self.answers.pressure(msg)
