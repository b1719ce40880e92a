"""The observer core: one-step prediction and free-run estimate per TCU step.

:class:`Observer` is fed every frame seen on the bus (live) or read from a log
(offline) and returns, for every valid ``TCU_Pressure``, an :class:`Estimate`
holding the ``OBS_Pressure`` signals. Both the daemon and ``rig observe --log``
run exactly this code, so a replayed log gives the live observer the same
predictions as the offline run.

Step alignment follows the TCU (:mod:`rig.tcu.runner`), whose clock mode the
observer learns from ``TCU_Status.Clock_Mode`` (estimates stay invalid until the
first one): in lockstep, step ``k`` ran on the command with ``Cmd_Tick == k``
(commands may be in flight ahead of their answers); in realtime, on the last
valid ``HIL_DutyCmd`` received before ``TCU_Pressure`` ``k``. The model is
pushed ``(u_k, y_k)``, ``y_k`` the step's ``P_Eff``, and predicts ``y_{k+1}``.

The model was trained on data low-passed at 10 Hz (zero-phase, offline; the
``prefilter`` of its header), so duties and pressure pass the same Butterworth
causally (:class:`rig.ident.filtering.CausalLowpass`) before they reach it: the
estimates and the residual are of the low-passed pressure, the signal the model
predicts.

The observer follows the oil temperature ``TCU_Status.Oil_Temp``: with models scheduled by
temperature (:class:`rig.observer.models.ScheduledModel`) it runs the band trained nearest
to it, switching (warmed up like a reloaded model) when another band becomes nearer; and it
warns once when the temperature is more than :data:`OIL_TEMP_MARGIN_C` outside every
temperature the model was trained at (the model header's ``oil_temps_c``).

Diagnosis: given a detector calibration (:class:`rig.diagnosis.detector.Calibration`, the
models directory's ``diagnosis.npz``), every estimate also passes the
:class:`~rig.diagnosis.detector.Detector`: its one-step residual, its free-run residual
(``p_eff_model - p_eff_sim``), the operating point ``(p_eff_sim, oil temperature)`` and the
bus events counted since the previous estimate (E2E rejects, counter skips, step gaps, stale
command pairings, late frames: see below). A restarted TCU is a new run, not a bus event: its
``TCU_Status.Plant_Time`` goes back, which restarts the sequence checks of its messages, and
its ``Step_Tick`` starts at 0, where the observer starts afresh. The alarm in force is the
estimate's ``alarm``, whose ``OBS_Fault`` signals :meth:`Estimate.fault_signals` gives; bus
events give the bus class, never a plant fault. Without a calibration there is no diagnosis
and ``alarm`` is ``None``.

Input checks follow the TCU's E2E receiver policy (:mod:`rig.tcu.core`): a bad
CRC, DLC or range, or a repeated counter, is counted and the frame ignored. A
skipped counter means frames were lost in between; the frame itself is intact,
so it is used, and the loss is handled where it matters: a missing step (a
``Step_Tick`` jump) re-initialises the delay lines, and validity stays cleared
until they are refilled. Stale commands are treated the same way: in realtime no
valid command for ``stale_after`` seconds (frame timestamps), in lockstep no
command for the step's tick, and in both a ``TCU_Pressure`` flagging command
timeout or failsafe, since the plant then ran on inputs the observer does not know.

Late frames (realtime): the TCU sends a step's ``TCU_Pressure`` before the ``TCU_Status``
that follows that step, whose ``Plant_Time`` counts the steps run. A ``TCU_Pressure`` after a
``TCU_Status`` whose tick is not past that status's last step was held back on the way
(``stats.late``, a bus event): its intact content would be paired with a newer command. In
lockstep the host keeps several commands in flight by design, so lateness is not checked.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Sequence
from typing import NamedTuple, Protocol

import can

from rig.codec import Codec, CounterCheck
from rig.diagnosis.detector import Alarm, Calibration, Detector
from rig.errors import E2EError
from rig.ident.filtering import CausalLowpass
from rig.observer.kernel import compiled_predictor
from rig.observer.models import ScheduledModel, trained_oil_temps
from rig.observer.stats import ObserverStats
from rig.vocab import COMMAND, PRESSURE, STATUS, STEP_S, tick_modulus

#: Seconds without a valid ``HIL_DutyCmd`` after which commands are stale.
STALE_AFTER = 0.050
#: ``(u, y)`` steps kept since the last re-initialisation, to warm up swapped models.
HISTORY = 256
#: Lockstep: valid commands kept by tick, waiting for their ``TCU_Pressure`` answer.
PENDING_COMMANDS = 256
#: ``OBS_Pressure`` pressures are 16-bit signed at 0.001 bar.
PRESSURE_LIMIT = 32.767
#: The bus oil temperature may lie this far outside the model's trained temperatures (deg C)
#: before the observer warns that the model was not trained there.
OIL_TEMP_MARGIN_C = 10.0
#: The detector's oil temperature (deg C) before the first ``TCU_Status`` (the TCU's default).
DEFAULT_OIL_TEMP_C = 40.0
#: ``OBS_Fault`` while no alarm is in force (``Step_Tick`` is added per frame).
NO_FAULT: dict[str, float | int] = {
    "Fault_Detected": 0,
    "Fault_Class": 0,
    "Fault_Confidence": 0.0,
    "Time_Since_Onset": 0.0,
}

log = logging.getLogger(__name__)


class StepPredictor(Protocol):
    """Single-step inference with its own delay lines (:class:`rig.ident.delays.DelayPredictor`)."""

    @property
    def ready(self) -> bool:
        """True once the delay lines are full."""

    def reset(self) -> None:
        """Empty the delay lines."""

    def push(self, u_k: Sequence[float], y_k: float) -> None:
        """Append step ``k``: inputs ``(pcsv_duty, sol_duty)`` and measured output."""

    def predict_next(self) -> float:
        """One-step-ahead ``y_{k+1}`` from measured outputs."""

    def simulate_next(self) -> float:
        """Free-run ``y_{k+1}`` from the model's own past outputs."""


class StepModel(Protocol):
    """Anything that makes a :class:`StepPredictor` (the identifier's models)."""

    def predictor(self) -> StepPredictor: ...

    @property
    def prefilter(self) -> dict | None:
        """The low-pass its training data went through (a model header's ``prefilter``), if any."""


class Estimate(NamedTuple):
    """The observer's answer to one ``TCU_Pressure`` frame (step ``step_tick``).

    A named tuple: one is made per frame, and a tuple is the cheapest immutable record to
    make (less than half a frozen dataclass's time with these twelve fields).

    ``p_eff`` is the measurement and ``p_eff_model`` the same low-passed as the
    model's training data (equal when it had no prefilter). ``p_eff_pred`` is the
    one-step-ahead prediction for the next step, ``p_eff_sim`` the free-run
    (virtual-sensor) estimate for this step, and ``residual`` this step's
    ``p_eff_model`` minus the prediction made for it one step earlier; each is
    ``0.0`` when its flag is cleared (``residual`` is valid exactly when
    ``sim_valid`` is). ``alarm`` is the diagnosis' alarm in force at this step (``None``
    without one, and always without a calibration). ``p_line`` is the received ``P_Line``
    (NaN: unknown) and ``duties`` the ``(PCSV, SOL)`` duties the step ran on (``None``:
    unknown).
    """

    step_tick: int
    timestamp: float
    p_eff: float
    p_eff_model: float
    pred_valid: bool
    p_eff_pred: float
    sim_valid: bool
    p_eff_sim: float
    residual: float
    alarm: Alarm | None = None
    p_line: float = math.nan
    duties: tuple[float, float] | None = None

    def signals(self) -> dict[str, float | int]:
        """The ``OBS_Pressure`` signal values (pressures clamped to the DBC range)."""
        return {
            "Pred_Valid": int(self.pred_valid),
            "Sim_Valid": int(self.sim_valid),
            "P_Eff_Pred": _clamp(self.p_eff_pred),
            "P_Eff_Sim": _clamp(self.p_eff_sim),
            "Residual": _clamp(self.residual),
        }

    def fault_signals(self) -> dict[str, float | int]:
        """The ``OBS_Fault`` signal values for this step (the alarm in force, if any)."""
        alarm = self.alarm
        if alarm is None:
            return {**NO_FAULT, "Step_Tick": self.step_tick}
        return alarm.signals(self.step_tick)


def _clamp(bar: float) -> float:
    return min(max(bar, -PRESSURE_LIMIT), PRESSURE_LIMIT)


def _finite(value: float) -> float | None:
    """A diverged model (NaN or inf) gives no estimate rather than a wrong one."""
    return value if math.isfinite(value) else None


class Observer:
    """Feed it bus frames; it answers every valid ``TCU_Pressure`` with an :class:`Estimate`.

    :param model: the combined MPC+APC model (anything with ``predictor()``).
    :param codec: the rig's codec (decodes and checks E2E protection).
    :param stale_after: command timeout in seconds, on frame timestamps.
    :param calibration: the detector's calibration for ``model``; ``None``: no diagnosis.
    """

    def __init__(
        self,
        model: StepModel,
        codec: Codec | None = None,
        stale_after: float = STALE_AFTER,
        calibration: Calibration | None = None,
    ) -> None:
        self.codec = codec or Codec()
        self.stale_after = stale_after
        self.stats = ObserverStats()
        self.command_id = self.codec.frame_id(COMMAND)
        self.pressure_id = self.codec.frame_id(PRESSURE)
        self.status_id = self.codec.frame_id(STATUS)
        #: The frame ids the observer uses; everything else can be dropped unread.
        self.input_ids = frozenset((self.command_id, self.pressure_id, self.status_id))
        self._tick_modulus = tick_modulus(self.codec, PRESSURE)
        self._counters = CounterCheck()
        self._model = model
        #: The oil temperature of the last ``TCU_Status`` (deg C), ``None`` before the first.
        self.oil_temp_c: float | None = None
        self.oil_temp_warned = False
        self._active = _band(model, None)
        self._predictor = _predictor(self._active)
        self._prefilter = _causal_prefilter(self._active)
        self._history: deque[tuple[tuple[float, float], float]] = deque(maxlen=HISTORY)
        self.lockstep: bool | None = None  # the TCU's clock mode, once a TCU_Status told it
        self._command: tuple[float, float] | None = None
        self._command_at = float("-inf")
        self._by_tick: dict[int, tuple[float, float]] = {}
        self._tick_order: deque[int] = deque()
        self._stale = True
        self._last_tick: int | None = None
        self._plant_time: float | None = None  # of the last TCU_Status
        #: Realtime: the tick of the TCU's last step before the last ``TCU_Status``, until
        #: the next ``TCU_Pressure`` is checked against it.
        self._status_tick: int | None = None
        self._pred: float | None = None  # prediction for the coming step
        self._sim: float | None = None  # free-run estimate for the coming step
        #: The diagnosis, ``None`` without a calibration.
        self.detector = None if calibration is None else Detector(calibration)
        #: Bus events counted so far, and up to the last estimate (the detector's input).
        self.bus_events = 0
        self._bus_events_seen = 0

    @property
    def model(self) -> StepModel:
        return self._model

    def feed(self, msg: can.Message) -> Estimate | None:
        """Check and use one frame; returns the estimate if it was a valid ``TCU_Pressure``."""
        arbitration_id = msg.arbitration_id
        if arbitration_id not in self.input_ids or msg.is_extended_id or msg.is_error_frame:
            return None
        if (
            arbitration_id == self.command_id
            and msg.timestamp - self._command_at > self.stale_after
        ):
            # Like the TCU: after a command timeout the next valid frame re-synchronises.
            self._counters.reset(COMMAND)
        try:
            frame = self.codec.decode(msg)
            if arbitration_id == self.status_id:
                self._on_plant_time(float(frame.signals["Plant_Time"]))
            verdict = self._counters.check(frame)
        except E2EError as exc:
            self.stats.rejected[exc.reason] += 1
            self.bus_events += 1
            return None
        if verdict == "repeated":
            self.stats.rejected["counter"] += 1
            self.bus_events += 1
            return None
        if verdict == "skipped":
            self.stats.counter_skips += 1
            self.bus_events += 1
        self.stats.processed += 1
        signals = frame.signals
        if arbitration_id == self.command_id:
            self._on_command(
                int(signals["Cmd_Tick"]),
                float(signals["PCSV_Duty"]),
                float(signals["SOL_Duty"]),
                msg.timestamp,
            )
            return None
        if arbitration_id == self.status_id:
            lockstep = bool(signals["Clock_Mode"])
            if self.lockstep is not None and lockstep != self.lockstep:
                self._reinitialise()  # the TCU restarted with the other clock
            self.lockstep = lockstep
            self._on_oil_temp(float(signals["Oil_Temp"]))
            if not lockstep:
                steps_run = round(float(signals["Plant_Time"]) / STEP_S)
                self._status_tick = (steps_run - 1) % self._tick_modulus
            return None
        failsafe = bool(signals["Cmd_Timeout"]) or bool(signals["Failsafe_Active"])
        return self.on_pressure(
            int(signals["Step_Tick"]),
            float(signals["P_Eff"]),
            msg.timestamp,
            failsafe,
            float(signals["P_Line"]),
        )

    def _on_plant_time(self, plant_time: float) -> None:
        """A ``TCU_Status`` whose ``Plant_Time`` went back is a restarted TCU: its counters
        start afresh, so the E2E sequence checks of its messages do too."""
        if self._plant_time is not None and plant_time < self._plant_time:
            self._counters.reset(STATUS)
            self._counters.reset(PRESSURE)
        self._plant_time = plant_time

    def _on_command(self, tick: int, pcsv: float, sol: float, timestamp: float) -> None:
        u = (pcsv, sol)
        self._command, self._command_at = u, timestamp
        if tick not in self._by_tick:
            self._tick_order.append(tick)
            if len(self._tick_order) > PENDING_COMMANDS:
                self._by_tick.pop(self._tick_order.popleft(), None)
        self._by_tick[tick] = u

    def _input_for(self, tick: int, timestamp: float) -> tuple[float, float] | None:
        """The duties the TCU ran step ``tick`` on, or ``None`` if they are unknown."""
        if self.lockstep is None:
            return None
        if self.lockstep:
            return self._by_tick.get(tick)
        if self._command is None or timestamp - self._command_at > self.stale_after:
            return None
        return self._command

    def on_pressure(
        self,
        tick: int,
        p_eff: float,
        timestamp: float,
        failsafe: bool = False,
        p_line: float = math.nan,
    ) -> Estimate:
        """Advance one step on a decoded, checked ``TCU_Pressure`` (``p_line`` NaN: unknown)."""
        self.stats.estimates += 1
        if self._status_tick is not None:
            behind = (self._status_tick - tick) % self._tick_modulus
            self._status_tick = None
            if behind < self._tick_modulus // 2:  # a step the status had already counted
                self.stats.late += 1
                self.bus_events += 1
        if self._last_tick is not None and tick != (self._last_tick + 1) % self._tick_modulus:
            self.stats.gaps += 1
            self._reinitialise()
            if tick == 0:  # the TCU restarted: a new run, as for a fresh observer
                self._stale = True
            else:
                self.bus_events += 1
        self._last_tick = tick
        u = None if failsafe else self._input_for(tick, timestamp)
        if u is None:
            if not self._stale:
                self.stats.stale += 1
                self.bus_events += 1
                self._reinitialise()
            self._stale = True
            alarm = None
            if self.detector is not None:
                alarm = self._diagnose(None, None, 0.0, p_eff, (p_line, math.nan, math.nan))
            return Estimate(
                tick, timestamp, p_eff, p_eff, False, 0.0, False, 0.0, 0.0, alarm, p_line
            )
        self._stale = False
        sim, pred = self._sim, self._pred
        self._history.append((u, p_eff))
        y = self._step(u, p_eff)
        alarm = None
        if self.detector is not None:
            alarm = self._diagnose(
                None if pred is None else y - pred,
                None if sim is None else y - sim,
                0.0 if sim is None else sim,
                p_eff,
                (p_line, u[0], u[1]),
            )
        return Estimate(
            step_tick=tick,
            timestamp=timestamp,
            p_eff=p_eff,
            p_eff_model=y,
            pred_valid=self._pred is not None,
            p_eff_pred=self._pred if self._pred is not None else 0.0,
            sim_valid=sim is not None,
            p_eff_sim=sim if sim is not None else 0.0,
            residual=y - pred if pred is not None else 0.0,
            alarm=alarm,
            p_line=p_line,
            duties=u,
        )

    def _diagnose(
        self,
        one_step: float | None,
        free_run: float | None,
        p_eff_sim: float,
        p_eff: float,
        line: tuple[float, float, float],
    ) -> Alarm | None:
        """One detector step on this estimate's residuals, its received ``P_Eff``, its
        ``(P_Line, PCSV, SOL)`` and the bus events since the last."""
        detector = self.detector
        assert detector is not None  # called only with a calibration
        events = self.bus_events - self._bus_events_seen
        self._bus_events_seen = self.bus_events
        oil = DEFAULT_OIL_TEMP_C if self.oil_temp_c is None else self.oil_temp_c
        return detector.update(one_step, free_run, (p_eff_sim, oil), events, p_eff, line)

    @property
    def active_model(self) -> StepModel:
        """The model running now: ``model``, or its band for the bus oil temperature."""
        return self._active

    @property
    def calibration(self) -> Calibration | None:
        """The detector's calibration, ``None`` when the observer runs without diagnosis."""
        return None if self.detector is None else self.detector.cal

    def swap_model(self, model: StepModel, calibration: Calibration | None = None) -> None:
        """Use ``model``, and a fresh detector on ``calibration`` (no diagnosis when it is
        ``None``), from the next step on; the model is warmed up on the steps seen since the
        last gap.

        Both are built and warmed up aside: if anything fails on the way the exception
        propagates and the observer keeps running the old model and detector, untouched.
        """
        detector = None if calibration is None else Detector(calibration)
        self._install(_band(model, self.oil_temp_c))
        self._model = model
        self.detector = detector
        self._bus_events_seen = self.bus_events
        self._check_oil_temp()

    def _install(self, active: StepModel) -> None:
        predictor = _predictor(active)
        prefilter = _causal_prefilter(active)
        pred = sim = None
        for u, y in self._history:
            pred, sim, _ = _advance(predictor, prefilter, u, y)
        self._active, self._predictor, self._prefilter = active, predictor, prefilter
        self._pred, self._sim = pred, sim

    def _on_oil_temp(self, oil_temp_c: float) -> None:
        self.oil_temp_c = oil_temp_c
        band = _band(self._model, oil_temp_c)
        if band is not self._active:
            log.info("oil at %.1f C: switching to the model trained nearest it", oil_temp_c)
            self._install(band)
        self._check_oil_temp()

    def _check_oil_temp(self) -> None:
        """Warn once when the bus oil temperature is outside what the model was trained at."""
        temps = trained_oil_temps(self._model)
        t = self.oil_temp_c
        if self.oil_temp_warned or t is None or not temps:
            return
        if min(temps) - OIL_TEMP_MARGIN_C <= t <= max(temps) + OIL_TEMP_MARGIN_C:
            return
        self.oil_temp_warned = True
        log.warning(
            "oil at %.1f C on the bus, but the model was trained at %s C only: "
            "its estimates there are not validated",
            t,
            ", ".join(f"{x:g}" for x in temps),
        )

    def _step(self, u: tuple[float, float], y: float) -> float:
        """Push one step into the model; returns the measurement as the model saw it."""
        self._pred, self._sim, y = _advance(self._predictor, self._prefilter, u, y)
        return y

    def _reinitialise(self) -> None:
        self._predictor.reset()
        if self._prefilter is not None:
            self._prefilter.reset()
        self._history.clear()
        self._pred = self._sim = None


def _band(model: StepModel, oil_temp_c: float | None) -> StepModel:
    """The model to run at ``oil_temp_c``: a schedule's nearest band, else ``model`` itself."""
    return model.for_oil_temp(oil_temp_c) if isinstance(model, ScheduledModel) else model


def _predictor(model: StepModel) -> StepPredictor:
    """The model's compiled predictor where there is one (NARX parts), else its own."""
    compiled = compiled_predictor(model)
    return model.predictor() if compiled is None else compiled


def _advance(
    predictor: StepPredictor, prefilter: CausalLowpass | None, u: tuple[float, float], y: float
) -> tuple[float | None, float | None, float]:
    """One step of ``predictor`` (after ``prefilter``): ``(prediction, free run, y as seen)``."""
    if prefilter is not None:
        pcsv, sol, y = prefilter.step((u[0], u[1], y))
        u = (pcsv, sol)
    predictor.push(u, y)
    if not predictor.ready:
        return None, None, y
    return _finite(predictor.predict_next()), _finite(predictor.simulate_next()), y


def _causal_prefilter(model: StepModel) -> CausalLowpass | None:
    """The model's training low-pass, run causally on duties and pressure; ``None`` without one."""
    return CausalLowpass.from_header(model.prefilter, channels=3) if model.prefilter else None
