"""The controller's copy of the identified combined model: rollouts, maps, the virtual sensor.

The controller runs the combined model's *coupled* part, the NARX network on both
duties that is the combined model's prediction wherever both duties move
(:mod:`rig.ident.combined`): a closed loop moves SOL all the time and PCSV with the
line-pressure rule, and keeps SOL below its 100 % hold and PCSV above its 10 % hold
(:data:`SOL_LIMITS`, :func:`line_pressure_duty`), so the min-rule's region is never
entered. The MPC part (SOL held at 100 %) gives the clutch's saturation level per
PCSV duty, which the line-pressure rule uses.

The model was trained on data low-passed at 10 Hz (zero-phase). Fed raw duty steps,
which it never saw, its free run chatters; so the controllers pass the duties they
command, and the measured pressure they compare with its output, through the same
Butterworth run causally (:class:`Prefilter`). Its output is then the low-passed
pressure, which lags the pressure by the filter's group delay.

Everything here is computed from the model file, never from the plant: the
steady-state map (:meth:`ControlModel.steady_state`, a batched free run to
steady state on a grid), its inverse (the PI's feedforward), and the
first-order-plus-dead-time fit of its step response (the PI's tuning).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rig.errors import ModelFileError
from rig.ident.combined import CombinedModel
from rig.ident.narx import NarxModel
from rig.profiles.presets import PCSV_HOLD, PCSV_RANGE, SOL_HOLD
from rig.vocab import STEP_S

#: SOL duty range the controllers command (%): the coupled part's training range
#: (20-100 %) short of the 100 % hold, where the min-rule would take over. Below
#: about 50 % the clutch is open whatever the duty.
SOL_LIMITS = (20.0, 95.0)
#: PCSV duty range of the line-pressure rule (%): the working range, short of the 10 % hold.
PCSV_LIMITS = (PCSV_HOLD + 1.0, PCSV_RANGE[1])
#: Line-pressure rule: the clutch's saturation level is kept this far above the request (bar).
LINE_MARGIN_BAR = 1.0
#: Grids of the steady-state map (duty, %).
SOL_GRID = np.arange(SOL_LIMITS[0], SOL_LIMITS[1] + 0.5, 1.0)
PCSV_GRID = np.linspace(PCSV_LIMITS[0], PCSV_LIMITS[1], 6)
#: Steps of free run to steady state (the slowest settling of the shipped model is < 1 s).
SETTLE_STEPS = 300


def _sigmoid(a: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * a))


class Prefilter:
    """The model's training low-pass (its header's ``prefilter``) in state-space form, causal.

    The model maps low-passed duties to low-passed pressure, so the controller filters
    what it feeds the model and what it compares with it. State space (rather than
    :class:`rig.ident.filtering.CausalLowpass`) because the MPC needs the filter's
    response to a whole future input sequence at once: ``free(x, n) + toeplitz @ u``.
    """

    def __init__(self, sos: np.ndarray, horizon: int) -> None:
        from scipy import signal

        a, b, c, d = signal.zpk2ss(*signal.sos2zpk(np.asarray(sos, dtype=float)))
        self.A, self.B, self.C, self.D = a, b[:, 0], c[0], float(d[0, 0])
        self.nx = a.shape[0]
        # steady state per unit input: x = (I - A)^-1 B, output C x + D
        self._x_unit = np.linalg.solve(np.eye(self.nx) - a, self.B)
        self._dc = float(self.C @ self._x_unit + self.D)
        powers = [np.eye(self.nx)]
        for _ in range(horizon):
            powers.append(a @ powers[-1])
        #: rows C A^j: the free response of y[j], j = 0..horizon - 1, to the state before u[0]
        self.free = np.array([self.C @ powers[j] for j in range(horizon)])
        h = [self.D] + [float(self.C @ powers[j] @ self.B) for j in range(horizon)]
        #: the response of y[j] to u[i]: h[j - i] (lower triangular Toeplitz)
        self.toeplitz = np.array(
            [[h[j - i] if j >= i else 0.0 for i in range(horizon)] for j in range(horizon)]
        )
        self.group_delay_s = self._group_delay()

    def _group_delay(self) -> float:
        """Low-frequency group delay (s) on the 10 ms grid, from the impulse response's centroid."""
        x, impulse = np.zeros(self.nx), []
        u = 1.0
        for _ in range(400):
            impulse.append(float(self.C @ x + self.D * u))
            x = self.A @ x + self.B * u
            u = 0.0
        impulse_arr = np.array(impulse)
        return (
            float(np.sum(np.arange(len(impulse_arr)) * impulse_arr) / np.sum(impulse_arr)) * STEP_S
        )

    def settled(self, value: float) -> np.ndarray:
        """The state of the filter held at ``value`` (a held signal passes unchanged)."""
        return self._x_unit * (value / self._dc)

    def step(self, x: np.ndarray, u: float) -> tuple[np.ndarray, float]:
        """One sample: ``(next state, filtered value)``."""
        return self.A @ x + self.B * u, float(self.C @ x + self.D * u)

    def predict(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Filtered values of the next ``len(u)`` inputs from state ``x`` (state before u[0])."""
        n = len(u)
        return self.free[:n] @ x + self.toeplitz[:n, :n] @ u


@dataclass(frozen=True)
class Fopdt:
    """First-order plus dead time ``K e^{-theta s} / (tau s + 1)`` (K in bar/%, times in s)."""

    gain: float
    tau_s: float
    dead_s: float
    operating_point: dict

    def to_dict(self) -> dict:
        return {
            "gain_bar_per_pct": self.gain,
            "tau_s": self.tau_s,
            "dead_time_s": self.dead_s,
            "operating_point": self.operating_point,
        }


class NarxState:
    """Delay lines of one two-input NARX part in normalised units, fed one step at a time.

    ``push(pcsv, sol, y)`` appends step k (the duties applied at k and the output at k);
    ``next_output()`` is the model's y[k+1]. The same state seeds every rollout.
    """

    def __init__(self, part: NarxModel) -> None:
        s = part.structure
        self.na, self.nb, self.nk = s.na, s.nb, s.nk
        self.ylags = np.zeros(s.na)
        self.uhist = np.zeros((s.nk + s.nb, s.n_u))
        self._part = part
        self.count = 0

    def reset_to(self, pcsv: float, sol: float, y: float) -> None:
        """Fill every delay line with one held input and output (a steady state's history)."""
        p = self._part
        self.ylags[:] = (y - p.norm.y_mean) / p.norm.y_std
        self.uhist[:] = (np.array([pcsv, sol]) - p.norm.u_mean) / p.norm.u_std
        self.count = self.na + self.nk + self.nb

    def push(self, pcsv: float, sol: float, y: float) -> None:
        p = self._part
        self.ylags[1:] = self.ylags[:-1]
        self.ylags[0] = (y - p.norm.y_mean) / p.norm.y_std
        self.uhist[1:] = self.uhist[:-1]
        self.uhist[0] = (np.array([pcsv, sol]) - p.norm.u_mean) / p.norm.u_std
        self.count += 1

    def regressor(self) -> np.ndarray:
        """The regressor of y[k+1]: output lags, then per input the taps u[k+1-nk-j]."""
        taps = self.uhist[self.nk - 1 : self.nk + self.nb].T.reshape(-1)
        return np.concatenate([self.ylags, taps])


class ControlModel:
    """The combined model's coupled part as the controllers use it; see the module doc."""

    def __init__(self, model: CombinedModel, source: str = "") -> None:
        coupled = model.coupled
        if not isinstance(coupled, NarxModel) or not isinstance(model.mpc, NarxModel):
            raise ModelFileError(
                f"{source or 'model'}: the controller needs a combined model with a coupled NARX "
                "part (trained with combined-id by `rig identify`)"
            )
        self.model = model
        self.source = source
        self.part = coupled
        s = coupled.structure
        self.na, self.nb, self.nk = s.na, s.nb, s.nk
        self.dt = coupled.dt
        norm = coupled.norm
        self.y_mean, self.y_std = norm.y_mean, norm.y_std
        self.u_mean, self.u_std = norm.u_mean.astype(float), norm.u_std.astype(float)
        limits = coupled.output_limits or (
            self.y_mean - 1e3 * self.y_std,
            self.y_mean + 1e3 * self.y_std,
        )
        self.lo_n = (limits[0] - self.y_mean) / self.y_std
        self.hi_n = (limits[1] - self.y_mean) / self.y_std
        self.W1, self.b1, self.w2, self.b2 = coupled.W1, coupled.b1, coupled.w2, coupled.b2
        #: The network and its scaling as :func:`rig.control.kernel.mpc_step` takes them.
        self.network = (
            self.W1, self.b1, self.w2, self.b2, self.lo_n, self.hi_n, self.na, self.nb, self.nk,
            float(self.u_mean[0]), float(self.u_std[0]), float(self.u_mean[1]),
            float(self.u_std[1]), float(self.y_mean), float(self.y_std),
        )  # fmt: skip
        #: Columns of the SOL taps in the regressor.
        self.sol_cols = slice(self.na + self.nb + 1, self.na + 2 * (self.nb + 1))
        self._ss: tuple[np.ndarray, np.ndarray] | None = None
        self._sat: np.ndarray | None = None

    @classmethod
    def load(cls, models: Path, oil_temp_c: float | None = None) -> ControlModel:
        """Load through the observer's loader (:func:`rig.observer.models.load_observer_model`);
        of models scheduled by oil temperature, the one nearest ``oil_temp_c``."""
        from rig.observer.models import ScheduledModel, load_observer_model

        model = load_observer_model(models)
        if isinstance(model, ScheduledModel):
            model = model.for_oil_temp(oil_temp_c)
        return cls(model, str(models))

    def prefilter(self, horizon: int) -> Prefilter:
        """The model's training low-pass, with prediction matrices over ``horizon`` steps."""
        spec = self.model.prefilter
        if spec is None:  # a model trained on unfiltered data: an identity filter
            return Prefilter(np.array([[1.0, 0.0, 0.0, 1.0, 0.0, 0.0]]), horizon)
        return Prefilter(np.array(spec["sos"], dtype=float), horizon)

    def state(self) -> NarxState:
        return NarxState(self.part)

    # -- one step and rollouts ---------------------------------------------------------

    def next_output(self, state: NarxState) -> float:
        """The model's y[k+1] (bar) after ``state`` holds step k."""
        x = state.regressor()
        yn = float(np.dot(self.w2, _sigmoid(self.W1 @ x + self.b1))) + self.b2
        return min(max(yn, self.lo_n), self.hi_n) * self.y_std + self.y_mean

    def rollout(
        self, state: NarxState, pcsv: np.ndarray, sol: np.ndarray, jacobian: bool = False
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Free run from ``state`` (step k pushed) on future duties u[k+1..k+N].

        Returns the outputs y[k+1..k+N+1] (bar, N + 1 values) and, with ``jacobian``,
        their analytic derivatives with respect to the SOL duties (N + 1, N) in bar/%,
        by forward sensitivities through the output feedback.
        """
        from rig.control import kernel  # numba loads when a controller runs, not for --help

        n = len(sol)
        zp = (np.asarray(pcsv, dtype=float) - self.u_mean[0]) / self.u_std[0]
        zs = (np.asarray(sol, dtype=float) - self.u_mean[1]) / self.u_std[1]
        # input histories newest first, extended by the future inputs
        hp = np.concatenate([zp[::-1], state.uhist[:, 0]])
        hs = np.concatenate([zs[::-1], state.uhist[:, 1]])
        out, jac = kernel.rollout(
            state.ylags, hp, hs, self.W1, self.b1, self.w2, self.b2,
            self.lo_n, self.hi_n, self.na, self.nb, self.nk, n, jacobian,
        )  # fmt: skip
        y = out * self.y_std + self.y_mean
        if not jacobian:
            return y, None
        return y, jac * (self.y_std / self.u_std[1])

    def free_run(self, pcsv: np.ndarray, sol: np.ndarray, steps: int = SETTLE_STEPS) -> np.ndarray:
        """Steady-state outputs for held duty pairs (batched free run of ``steps`` steps)."""
        pcsv = np.asarray(pcsv, dtype=float).reshape(-1)
        sol = np.asarray(sol, dtype=float).reshape(-1)
        zp = (pcsv - self.u_mean[0]) / self.u_std[0]
        zs = (sol - self.u_mean[1]) / self.u_std[1]
        taps = np.hstack(
            [np.repeat(zp[:, None], self.nb + 1, 1), np.repeat(zs[:, None], self.nb + 1, 1)]
        )
        # from the open clutch (the bottom of the output range): a network's steady state can
        # depend on where it starts, and a clutch is filled from open
        ylags = np.full((len(pcsv), self.na), self.lo_n)
        for _ in range(steps):
            x = np.hstack([ylags, taps])
            yn = np.clip(
                _sigmoid(x @ self.W1.T + self.b1) @ self.w2 + self.b2, self.lo_n, self.hi_n
            )
            ylags[:, 1:] = ylags[:, :-1]
            ylags[:, 0] = yn
        return ylags[:, 0] * self.y_std + self.y_mean

    # -- static maps -------------------------------------------------------------------

    def steady_state(self) -> tuple[np.ndarray, np.ndarray]:
        """``(PCSV_GRID, P)``: P[i, j] the steady P_eff at PCSV_GRID[i] and SOL_GRID[j]."""
        if self._ss is None:
            pp, ss = np.meshgrid(PCSV_GRID, SOL_GRID, indexing="ij")
            p = self.free_run(pp.ravel(), ss.ravel()).reshape(pp.shape)
            # a steady-state map of a pressure reducing valve rises with the duty: enforce it
            # (strictly, so it can be inverted) against the network's small wiggles
            p = np.maximum.accumulate(p, axis=1) + 1e-6 * np.arange(len(SOL_GRID))
            self._ss = (PCSV_GRID, p)
        return self._ss

    def _row(self, pcsv: float) -> np.ndarray:
        from rig.control import kernel

        grid, p = self.steady_state()
        return kernel.map_row(float(pcsv), grid, p)

    def steady_pressure(self, pcsv: float, sol: float) -> float:
        """The map's P_eff (bar) at held duties."""
        from rig.control import kernel

        return float(kernel.interp(float(sol), SOL_GRID, self._row(pcsv)))

    def feedforward(self, pcsv: float, pressure: float) -> float:
        """The SOL duty (%) whose steady P_eff at ``pcsv`` is ``pressure`` (the map inverted)."""
        from rig.control import kernel

        return float(kernel.interp(float(pressure), self._row(pcsv), SOL_GRID))

    def saturation_levels(self) -> np.ndarray:
        """P_eff (bar) at SOL held at 100 % for each PCSV_GRID duty: the MPC part's steady state."""
        if self._sat is None:
            mpc = self.model.mpc
            levels = []
            for pcsv in PCSV_GRID:
                sim = self.model.min_rule.simulate(
                    np.column_stack([np.full(SETTLE_STEPS, pcsv), np.full(SETTLE_STEPS, SOL_HOLD)]),
                    np.full(SETTLE_STEPS, mpc.norm.y_mean),
                )
                levels.append(sim[-1])
            self._sat = np.minimum.accumulate(np.array(levels))  # falls with PCSV
        return self._sat

    def line_pressure_duty(self, request: float) -> float:
        """PCSV duty (%) of the line-pressure rule for a clutch request (bar).

        A TCU's line-pressure scheduler: the highest PCSV duty (the lowest line pressure,
        the least pump loss) whose clutch saturation level is at least the request plus
        :data:`LINE_MARGIN_BAR`, within :data:`PCSV_LIMITS`. On the default unit PCSV
        10-30 % gives a line pressure of about 8.2-6.3 bar and a saturation level of
        7.4-5.5 bar, so requests up to 4.5 bar run at 30 %.
        """
        levels = self.saturation_levels()
        # levels fall with PCSV: interpolate PCSV over the reversed (rising) levels
        duty = np.interp(request + LINE_MARGIN_BAR, levels[::-1], PCSV_GRID[::-1])
        return float(np.clip(duty, *PCSV_LIMITS))

    # -- tuning ------------------------------------------------------------------------

    def fopdt(self, pcsv: float, p_from: float, p_to: float) -> Fopdt:
        """FOPDT fit of the model's step response between two steady pressures at ``pcsv``.

        SOL steps between the map's duties for ``p_from`` and ``p_to``; the fit is the
        two-point method (28 % and 63 % of the change): ``tau = 1.5 (t63 - t28)``,
        ``theta = t63 - tau``.
        """
        u0, u1 = self.feedforward(pcsv, p_from), self.feedforward(pcsv, p_to)
        state = self.state()
        y0 = float(self.free_run(np.array([pcsv]), np.array([u0]))[0])
        state.reset_to(pcsv, u0, y0)
        steps = SETTLE_STEPS
        # the model maps low-passed duties to low-passed pressure: step the filtered duty and
        # take the filter's own delay off the fitted dead time
        lowpass = self.prefilter(steps)
        sol = lowpass.predict(lowpass.settled(u0), np.full(steps, u1))
        y, _ = self.rollout(state, np.full(steps, pcsv), sol)
        change = y[-1] - y0
        if abs(u1 - u0) < 1e-6 or abs(change) < 1e-3:
            raise ModelFileError(
                f"{self.source or 'model'}: no step response between {p_from} and {p_to} bar "
                f"at PCSV {pcsv:.1f} % to tune on"
            )
        frac = (y - y0) / change
        t = self.dt * np.arange(1, steps + 2)  # y[k+1] follows u[k] applied from step 0
        t28 = float(np.interp(0.283, np.maximum.accumulate(frac), t))
        t63 = float(np.interp(0.632, np.maximum.accumulate(frac), t))
        tau = max(1.5 * (t63 - t28), self.dt)
        dead = max(t63 - tau - lowpass.group_delay_s, 0.0)
        return Fopdt(
            change / (u1 - u0),
            tau,
            dead,
            {
                "pcsv_pct": pcsv,
                "sol_from_pct": u0,
                "sol_to_pct": u1,
                "p_from_bar": y0,
                "p_to_bar": float(y[-1]),
            },
        )


class VirtualSensor:
    """The sensorless feedback: the model's free run on the commanded duties.

    ``update(pcsv, sol)`` takes the duties applied at step k and returns the model's
    low-passed P_eff for step k (what ``OBS_Pressure.P_Eff_Sim`` estimates), computed
    from step k - 1 and earlier, so it needs nothing from the bus.
    """

    def __init__(self, model: ControlModel) -> None:
        self.model = model
        self.lowpass = model.prefilter(0)
        self.state = model.state()
        self.estimate = 0.0

    def start(self, pcsv: float, sol: float) -> None:
        self.estimate = self.model.steady_pressure(pcsv, sol)
        self.state.reset_to(pcsv, sol, self.estimate)
        self.xp, self.xs = self.lowpass.settled(pcsv), self.lowpass.settled(sol)

    def update(self, pcsv: float, sol: float) -> float:
        current = self.estimate
        self.xp, pf = self.lowpass.step(self.xp, pcsv)
        self.xs, sf = self.lowpass.step(self.xs, sol)
        self.state.push(pf, sf, current)
        self.estimate = self.model.next_output(self.state)
        return current
