"""Controllers behind one interface, and their registry (``rig control --controller NAME``).

A controller is built on the identified model (:class:`~rig.control.model.ControlModel`),
started from the held duties and pressure before step 0 (:meth:`Controller.start`), and
then called once per step with an :class:`Observation` of step k; it returns the SOL
duty of step k + 1. PCSV follows the line-pressure rule and is given to it. Add a
controller by subclassing :class:`Controller` and decorating it with :func:`register`.

- ``pi``: PI with anti-windup on the measured (or virtual-sensor) pressure plus the
  static feedforward of the identified steady-state map, SIMC-tuned on the model.
- ``ilc``: the ``pi`` controller plus a feedforward learnt over the repeated shifts of
  a run, iteration to iteration (iterative learning control).
- ``mpc``: model predictive control on the identified model: the model's free run on
  the commanded duties plus a SOL offset estimated from the feedback, one
  damped Gauss-Newton iteration per step on the network's analytic Jacobian
  (real-time iteration), warm-started from the previous solution, box and rate
  constraints by projection.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from rig.control.model import (
    PCSV_LIMITS,
    SOL_GRID,
    SOL_LIMITS,
    ControlModel,
    NarxState,
    Prefilter,
)
from rig.control.reference import OPEN_BAR
from rig.errors import ConfigError
from rig.vocab import STEP_S

#: Largest SOL change per step either controller commands (%/step).
SOL_RATE = 15.0
#: The MPC's SOL offset estimate is updated only where the map's gain exceeds this (bar/%):
#: where the clutch is open or saturated the pressure says nothing about the offset.
OFFSET_MIN_GAIN = 0.1
#: The largest SOL offset (%) the MPC attributes to the unit (a tolerance band, not a fault).
OFFSET_MAX = 10.0
#: Steps of reference preview a controller is given (the MPC's horizon).
PREVIEW = 20


@dataclass(frozen=True)
class Observation:
    """Step k as a controller sees it.

    ``pcsv``/``sol``: the duties applied at k; ``pressure``: the feedback for k (bar),
    the measured ``P_Eff`` or, with ``filtered``, the model's low-passed virtual-sensor
    value; ``reference``: the request for k + 1 .. k + 1 + PREVIEW (bar);
    ``pcsv_plan``: the rule's PCSV duties for k + 1 .. k + PREVIEW (%); ``step``: k
    (-1 where the caller has no step index).
    """

    pcsv: float
    sol: float
    pressure: float
    filtered: bool
    reference: np.ndarray
    pcsv_plan: np.ndarray
    step: int = -1


class Controller(ABC):
    """One SOL duty per step from an :class:`Observation`; see the module doc."""

    name: ClassVar[str]
    description: ClassVar[str]

    def __init__(self, model: ControlModel) -> None:
        self.model = model
        self.sol_limits = SOL_LIMITS
        self.rate = SOL_RATE

    def prepare(self, reference: np.ndarray) -> None:  # noqa: B027 (a hook, optional)
        """The whole request of the coming run (bar per step), before its first :meth:`start`.

        Most controllers need only the preview of each :class:`Observation`; one that
        learns over a run's repeated shifts (``ilc``) finds them here.
        """

    @abstractmethod
    def start(self, pcsv: float, sol: float, pressure: float) -> None:
        """Begin from duties and a pressure held before step 0 (also after a failsafe)."""

    @abstractmethod
    def update(self, obs: Observation) -> float:
        """The SOL duty (%) for step k + 1."""

    def settings(self) -> dict:
        """What the controller was configured with (for the run's metadata)."""
        return {"sol_limits_pct": list(self.sol_limits), "sol_rate_pct_per_step": self.rate}

    def _limit(self, sol: float, previous: float) -> float:
        sol = min(max(sol, previous - self.rate), previous + self.rate)
        return min(max(sol, self.sol_limits[0]), self.sol_limits[1])


CONTROLLERS: dict[str, type[Controller]] = {}


def register(cls: type[Controller]) -> type[Controller]:
    """Class decorator: make ``cls`` selectable as ``--controller cls.name``."""
    if cls.name in CONTROLLERS:
        raise ValueError(f"controller {cls.name!r} is registered twice")
    CONTROLLERS[cls.name] = cls
    return cls


def make_controller(name: str, model: ControlModel, **options) -> Controller:
    """The registered controller ``name`` on ``model``; :class:`ConfigError` for an unknown name."""
    try:
        cls = CONTROLLERS[name]
    except KeyError:
        raise ConfigError(
            f"unknown controller {name!r}; registered: {', '.join(sorted(CONTROLLERS))}"
        ) from None
    return cls(model, **options)


@register
class PiController(Controller):
    """PI with anti-windup plus the identified steady-state map as feedforward.

    ``u = FF(pcsv, r) + Kc (e + I)``, ``I += e dt / tau_I``. Gains by the SIMC rule
    (Skogestad 2003) on a first-order-plus-dead-time fit of the model's step response
    in the torque-phase range (2 -> 4 bar at the rule's PCSV for those requests):
    ``tau_c = theta``, ``Kc = tau / (K (tau_c + theta))``, ``tau_I = min(tau, 4 (tau_c + theta))``.
    Anti-windup by conditional integration: the integral does not grow while the
    duty is at a limit (box or rate) in the direction of the error.
    """

    name = "pi"
    description = "PI with anti-windup + steady-state-map feedforward, SIMC-tuned on the model"

    #: Torque-phase operating range the gains are tuned on (bar).
    TUNE_FROM, TUNE_TO = 2.0, 4.0

    def __init__(self, model: ControlModel) -> None:
        super().__init__(model)
        pcsv = model.line_pressure_duty(self.TUNE_TO)
        self.fit = model.fopdt(pcsv, self.TUNE_FROM, self.TUNE_TO)
        tau_c = max(self.fit.dead_s, STEP_S)
        self.kc = self.fit.tau_s / (self.fit.gain * (tau_c + self.fit.dead_s))
        self.tau_i = min(self.fit.tau_s, 4 * (tau_c + self.fit.dead_s))
        self.integral = 0.0
        self.sol = SOL_LIMITS[0]

    def settings(self) -> dict:
        return {
            **super().settings(),
            "tuning": "SIMC on the model's FOPDT step response",
            "fopdt": self.fit.to_dict(),
            "kc_pct_per_bar": self.kc,
            "tau_i_s": self.tau_i,
        }

    def start(self, pcsv: float, sol: float, pressure: float) -> None:
        self.integral = 0.0
        self.sol = sol

    def update(self, obs: Observation) -> float:
        r = float(obs.reference[0])
        pcsv = float(obs.pcsv_plan[0])
        e = r - obs.pressure
        ff = self.model.feedforward(pcsv, r)
        unlimited = ff + self.kc * (e + self.integral)
        sol = self._limit(unlimited, obs.sol)
        at_limit = (sol < unlimited and e > 0) or (sol > unlimited and e < 0)
        if not at_limit:
            self.integral += e * STEP_S / self.tau_i
            sol = self._limit(ff + self.kc * (e + self.integral), obs.sol)
        self.sol = sol
        return sol


@register
class IlcController(PiController):
    """PI+feedforward plus a SOL feedforward learnt over a run's repeated shifts (P-type ILC).

    :meth:`prepare` cuts the request into trials, each beginning where the request
    leaves the open clutch; trials with the same requests step for step are the
    iterations of one shift. The PI and its map feedforward run as in ``pi``; the learnt
    correction of the coming step is added before the duty limits. After iteration j of
    a shift ends, its correction becomes ``c[i] <- Q(c[i] + L e[i + d])``: ``e`` the
    error (request minus feedback) of that iteration, ``d`` the delay in steps from a
    command to the feedback it moves (the FOPDT dead time, plus the low-pass's delay for
    the low-passed virtual sensor, plus the one step a command waits),
    ``L = ILC_GAIN / K`` (``K`` the FOPDT gain, so each iteration removes about that
    share of a steady error), ``Q`` a centred moving average over :data:`ILC_SMOOTH`
    steps, within +-:data:`ILC_MAX` %. An iteration interrupted by the safe duty (or
    without feedback) teaches nothing. All from the model and the rule; nothing here
    was tuned on a run.
    """

    name = "ilc"
    description = "PI+feedforward plus iterative learning control over repeated shifts"

    #: Share of an iteration's error the next iteration's correction removes (0 < g < 1).
    ILC_GAIN = 0.5
    #: Width of the zero-phase moving average over a correction (steps, odd).
    ILC_SMOOTH = 5
    #: Largest learnt correction (SOL %).
    ILC_MAX = 20.0
    #: The request is open at or below this (bar): a trial begins where it rises past it.
    OPEN_BELOW = OPEN_BAR + 0.1

    def __init__(self, model: ControlModel) -> None:
        super().__init__(model)
        self.learn_gain = self.ILC_GAIN / self.fit.gain
        lag = model.prefilter(0).group_delay_s
        #: per kind of feedback (low-passed or not): command to feedback, in steps
        self.delays = {
            filtered: round((self.fit.dead_s + (lag if filtered else 0.0)) / STEP_S) + 1
            for filtered in (False, True)
        }
        self.filtered = False
        self.prepare(np.zeros(2))

    def settings(self) -> dict:
        return {
            **super().settings(),
            "ilc": {
                "gain": self.ILC_GAIN,
                "learn_gain_pct_per_bar": self.learn_gain,
                "delay_steps": {"sensor": self.delays[False], "observer": self.delays[True]},
                "smooth_steps": self.ILC_SMOOTH,
                "max_pct": self.ILC_MAX,
            },
        }

    def prepare(self, reference: np.ndarray) -> None:
        p = np.asarray(reference, dtype=float)
        self.p_ref = p
        opens = p <= self.OPEN_BELOW
        starts = [0, *(k for k in range(1, len(p)) if opens[k - 1] and not opens[k])]
        ends = [*starts[1:], len(p)]
        self.trial_of = np.zeros(len(p), dtype=int)
        self.offset_in = np.zeros(len(p), dtype=int)
        #: per trial: the key of its shift (its requests), its first step and its errors
        self.trials: list[tuple[bytes, int, np.ndarray]] = []
        for index, (start, end) in enumerate(zip(starts, ends, strict=True)):
            self.trial_of[start:end] = index
            self.offset_in[start:end] = np.arange(end - start)
            key = np.round(p[start:end], 6).tobytes()
            self.trials.append((key, start, np.full(end - start, np.nan)))
        self.corrections: dict[bytes, np.ndarray] = {}
        #: (shift number, iteration, RMSE of the iteration in bar), in the order learnt
        self.history: list[tuple[int, int, float]] = []
        self._shift_numbers: dict[bytes, int] = {}

    def start(self, pcsv: float, sol: float, pressure: float) -> None:
        super().start(pcsv, sol, pressure)
        # a restart (after the safe duty) spoils the iteration under way
        for _, _, errors in self.trials:
            if np.isfinite(errors).any():
                errors[:] = np.nan

    def _learn(self, index: int) -> None:
        key, _, errors = self.trials[index]
        if not np.isfinite(errors).all():
            return
        number = self._shift_numbers.setdefault(key, len(self._shift_numbers))
        iteration = sum(1 for n, _, _ in self.history if n == number)
        self.history.append((number, iteration, float(np.sqrt(np.mean(errors**2)))))
        delay = self.delays[self.filtered]
        ahead = np.concatenate([errors[delay:], np.zeros(min(delay, len(errors)))])
        learnt = self.corrections.get(key, np.zeros(len(errors))) + self.learn_gain * ahead
        width = min(self.ILC_SMOOTH, len(learnt))
        padded = np.pad(learnt, width // 2, mode="edge")
        smooth = np.convolve(padded, np.ones(width) / width, mode="valid")[: len(learnt)]
        self.corrections[key] = np.clip(smooth, -self.ILC_MAX, self.ILC_MAX)
        errors[:] = np.nan

    def update(self, obs: Observation) -> float:
        k = obs.step
        if not 0 <= k < len(self.p_ref):
            raise ValueError("the ilc controller needs Observation.step within the prepared run")
        self.filtered = obs.filtered
        index = int(self.trial_of[k])
        _, start, errors = self.trials[index]
        errors[k - start] = self.p_ref[k] - obs.pressure
        if k - start == len(errors) - 1:
            self._learn(index)
        sol = super().update(obs)
        if k + 1 < len(self.p_ref):
            key = self.trials[int(self.trial_of[k + 1])][0]
            learnt = self.corrections.get(key)
            if learnt is not None:
                sol = self._limit(sol + float(learnt[self.offset_in[k + 1]]), obs.sol)
        self.sol = sol
        return sol


@register
class MpcController(Controller):
    """Model predictive control on the identified model; see the module doc.

    Cost over the horizon of ``horizon`` steps: the squared error of the predicted
    low-passed pressure against the reference delayed by the low-pass's group delay
    (the model predicts the pressure as its training data were filtered, which lags
    the pressure by that delay; delaying the request rather than filtering it keeps
    its steps sharp, which halved the fill overshoot), plus ``move_weight`` times the
    squared SOL moves. The SOL sequence is ``blocks`` values, each held
    ``horizon / blocks`` steps. With sensor feedback, the low-passed measurement corrects
    a SOL offset the model runs with: a unit from the tolerance band (coil resistance,
    spring preloads, orifices) mostly shifts its SOL characteristic, so each step the
    offset moves by ``offset_gain`` of the duty that explains the model's error (that
    error over the steady-state map's local gain, only where the gain exceeds
    :data:`OFFSET_MIN_GAIN`, within +-:data:`OFFSET_MAX`); with the virtual sensor there
    is nothing to correct. A step is one compiled call (:mod:`rig.control.kernel`).
    The weights (``move_weight``, ``offset_gain``) are selected by
    ``benchmarks/control_tuning.py`` on the tuning set only (random shifts,
    :func:`~rig.control.reference.tuning_reference`, on the default unit and a band unit of
    its own), never on the shift presets the bars are measured on (docs/control.md).
    """

    name = "mpc"
    description = "MPC on the identified NARX model: Gauss-Newton real-time iteration"

    def __init__(
        self,
        model: ControlModel,
        horizon: int = PREVIEW,
        blocks: int = 5,
        move_weight: float = 1e-3,
        offset_gain: float = 0.02,
        iterations: int = 1,
    ) -> None:
        super().__init__(model)
        if horizon < 10 or horizon > PREVIEW or horizon % blocks:
            raise ConfigError(
                f"MPC horizon {horizon}: must be 10..{PREVIEW} steps, a multiple of {blocks} blocks"
            )
        self.horizon, self.blocks = horizon, blocks
        self.move_weight, self.offset_gain, self.iterations = (
            move_weight,
            offset_gain,
            iterations,
        )
        self.lowpass: Prefilter = model.prefilter(horizon + 1)
        #: the model predicts the pressure low-passed, which lags it by the filter's delay
        self.ref_delay = round(self.lowpass.group_delay_s / STEP_S)
        #: the low-passed SOL over the horizon: free @ x + toeplitz @ u
        self.free = np.ascontiguousarray(self.lowpass.free[:horizon])
        self.toeplitz = np.ascontiguousarray(self.lowpass.toeplitz[:horizon, :horizon])
        lp = self.lowpass
        contiguous = np.ascontiguousarray
        self.filter_ss = (contiguous(lp.A), contiguous(lp.B), contiguous(lp.C), float(lp.D))
        grid, table = model.steady_state()
        self.ss_map = (grid, np.ascontiguousarray(table), SOL_GRID)
        self.state: NarxState = model.state()
        self.theta = np.zeros(blocks)
        self.ff_starts = 0
        # compile (or load from numba's cache) the step now, not in the first step: on a
        # clean checkout that takes seconds, which in realtime would lose the feedback
        self.start(PCSV_LIMITS[1], SOL_LIMITS[0], 0.0)
        self.update(
            Observation(
                PCSV_LIMITS[1], SOL_LIMITS[0], 0.0, False, np.zeros(PREVIEW + 1),
                np.full(PREVIEW, PCSV_LIMITS[1]),
            )
        )  # fmt: skip
        self.ff_starts = 0

    def settings(self) -> dict:
        return {
            **super().settings(),
            "horizon_steps": self.horizon,
            "blocks": self.blocks,
            "move_weight": self.move_weight,
            "offset_gain": self.offset_gain,
            "gauss_newton_iterations_per_step": self.iterations,
        }

    def start(self, pcsv: float, sol: float, pressure: float) -> None:
        # the model's free run from a steady state at the held duties
        y_model = self.model.steady_pressure(pcsv, sol)
        self.state.reset_to(pcsv, sol, y_model)
        self.filters = np.array([self.lowpass.settled(v) for v in (pcsv, sol, pressure)])
        #: [SOL offset (%), the model's output for the coming step (bar)]
        self.memory = np.array([0.0, y_model])
        self.past_ref: np.ndarray | None = None
        self.theta = np.full(self.blocks, float(sol))

    @property
    def offset(self) -> float:
        """The SOL offset (%) the sensor feedback attributes to the unit."""
        return float(self.memory[0])

    def update(self, obs: Observation) -> float:
        """One compiled step, :func:`rig.control.kernel.mpc_step` (see the class doc)."""
        from rig.control import kernel

        if self.past_ref is None:
            self.past_ref = np.full(self.ref_delay, float(obs.reference[0]))
        lo, hi = self.sol_limits
        from_ff = kernel.mpc_step(
            self.filters, *self.filter_ss, self.free, self.toeplitz, self.state.ylags,
            self.state.uhist, self.memory, self.past_ref, self.theta,
            float(obs.pcsv), float(obs.sol), float(obs.pressure), bool(obs.filtered),
            np.asarray(obs.reference, dtype=float), np.asarray(obs.pcsv_plan, dtype=float),
            self.move_weight, self.offset_gain, lo, hi, self.rate, self.iterations,
            OFFSET_MIN_GAIN, OFFSET_MAX, *self.ss_map, *self.model.network,
        )  # fmt: skip
        self.ff_starts += from_ff
        return float(self.theta[0])


def describe_controllers() -> str:
    return "; ".join(f"{name}: {cls.description}" for name, cls in sorted(CONTROLLERS.items()))
