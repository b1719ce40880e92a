"""The combined MPC-APC model: the paper's Fig. 6 min-rule, and a coupled extension.

The MPC model maps PCSV duty to the effective pressure at SOL 100 % (the saturation
level the supply sets); the APC model maps SOL duty to the effective pressure at
PCSV 10 % (maximum supply). The paper combines them as
``P_eff = min(APC(sol), MPC(pcsv))`` (:class:`MinRulePredictor`).

That rule cannot know that the clutch fills more slowly, and its reducing valve
comes off its stop later, when the supply is lower than at PCSV 10 %: fed the
plant's exact MPC and APC responses it still errs by up to 1.4 bar on validation 5.
A combined model may therefore carry a *coupled* part, a NARX network on both
duties ``(pcsv_duty, sol_duty)`` trained on an experiment in which both vary
(preset ``combined-id``). When present it is the combined model's prediction
wherever both duties move; while one duty has been held at its MPC or APC value
(SOL 100 % or PCSV 10 %) over the whole input delay line, the operating region the
MPC and APC parts were identified on, the min-rule predicts instead
(:class:`CoupledPredictor`). :attr:`CombinedModel.min_rule` is the paper's
combination alone.

The saturation level is measured only while the clutch sits at it: in one-step
mode the MPC part is fed the measured pressure while it is the limiting branch,
and runs on its own predictions otherwise; the APC part is fed the measured
pressure. In free run both are fed the combined model's own outputs.
"""

from __future__ import annotations

import numpy as np

from rig.errors import ConfigError
from rig.ident.delays import DelayModel, as_inputs
from rig.profiles.presets import HOLD_TOLERANCE, PCSV_HOLD, SOL_HOLD
from rig.vocab import COUPLED_PART, ModelKind

#: :attr:`CombinedModel.structure_name` of a model without a coupled part.
MIN_RULE = "min-rule"
#: Input columns of a combined model.
INPUTS = ("pcsv_duty", "sol_duty")
#: The MPC part's warm-up runs until its level moves less than this per step (bar), at most
#: ``WARMUP_MAX_STEPS`` steps.
WARMUP_TOLERANCE = 1e-5
WARMUP_MAX_STEPS = 5000


class MinRulePredictor:
    """Single-step inference for the paper's min-rule; inputs are ``(pcsv_duty, sol_duty)``.

    One-step mode feeds the MPC part the measured pressure while the MPC level is
    the limiting branch (the clutch at its supply-set saturation, where the
    measurement *is* the MPC output), and its own prediction otherwise; the free
    run feeds it only its own outputs. Both start from the MPC part's steady state
    for the first PCSV duty, reached from the first measured pressure.
    """

    def __init__(self, model: CombinedModel) -> None:
        self._mpc = model.mpc.predictor()
        self._apc = model.apc.predictor()
        self._mpc_model = model.mpc
        self._level_one = 0.0  # MPC level for the one-step prediction
        self._level_sim = 0.0  # MPC level for the free run
        self._sim: float | None = None
        self._count = 0
        self.n0 = model.n0

    @property
    def ready(self) -> bool:
        return self._count >= self.n0

    def reset(self) -> None:
        self._mpc.reset()
        self._apc.reset()
        self._sim = None
        self._count = 0

    def _at_supply_level(self, y_k: float) -> bool:
        """Whether the pressure measured at this step is the MPC output (the limiting branch)."""
        if self._apc.ready:
            return self._level_one < self._apc.predict_next()
        # Filling up: a pressure in the MPC range is the supply level.
        return self._in_mpc_range(y_k)

    def _mpc_limits(self) -> tuple[float, float]:
        """The range of pressures the MPC part was trained on (its output limits, else 5 sigma)."""
        limits = self._mpc_model.output_limits
        if limits is None:
            norm = self._mpc_model.norm
            limits = (norm.y_mean - 5 * norm.y_std, norm.y_mean + 5 * norm.y_std)
        return limits

    def _in_mpc_range(self, y: float) -> bool:
        lo, hi = self._mpc_limits()
        return lo <= y <= hi

    def _warm_up(self, pcsv: float, start: float) -> None:
        """Run the MPC part free at ``pcsv`` from ``start`` until its level settles.

        A start outside the MPC range (the clutch not at its supply level) begins at the top of
        that range: the MPC network can have a second, spurious fixed point below the true level
        (the default model at PCSV 10 %: 6.19 bar from its mean, 7.37 bar from above, measured
        7.40), and a level too high only lets the APC part's own prediction through.
        """
        level = start if self._in_mpc_range(start) else self._mpc_limits()[1]
        for _ in range(WARMUP_MAX_STEPS):
            self._mpc.push((pcsv,), level, level)
            previous, level = level, self._mpc.simulate_next()
            if abs(level - previous) < WARMUP_TOLERANCE:
                break
        self._level_one = self._level_sim = level

    def push(self, u_k, y_k: float, y_sim_k: float | None = None) -> None:
        """Append step k; ``y_sim_k`` overrides the free-run output fed back (default: the last)."""
        pcsv, sol = float(u_k[0]), float(u_k[1])
        if self._count == 0:
            self._warm_up(pcsv, y_k)
        limiting = self._at_supply_level(y_k)
        self._mpc.push((pcsv,), y_k if limiting else self._level_one, self._level_sim)
        self._level_one = self._mpc.predict_next()
        self._level_sim = self._mpc.simulate_next()
        self._apc.push((sol,), y_k, self._sim if y_sim_k is None else y_sim_k)
        self._sim = None
        self._count += 1

    def predict_next(self) -> float:
        """One-step-ahead: APC from measured pressures, limited by the MPC level."""
        return min(self._apc.predict_next(), self._level_one)

    def simulate_next(self) -> float:
        """Free run: APC from the combined model's own past outputs, limited by the MPC level."""
        y = min(self._apc.simulate_next(), self._level_sim)
        self._sim = y
        return y


class CoupledPredictor:
    """Single-step inference of a combined model with a coupled part; inputs ``(pcsv, sol)``.

    The coupled part predicts while both duties move. Once SOL has been held at 100 % (the
    MPC's region) or PCSV at 10 % (the APC's) over the whole input delay line of every part,
    the min-rule of the parts identified there predicts, until the duty leaves its hold.
    Both run on every step and are fed the same free-run output, so either can take over.
    """

    def __init__(self, model: CombinedModel) -> None:
        coupled = model.coupled
        if coupled is None:
            raise ConfigError("combined model: a coupled predictor needs a coupled part")
        self._coupled = coupled.predictor()
        self._min_rule = MinRulePredictor(model)
        self.n0 = model.n0
        #: Steps a duty must be held before the min-rule predicts: the longest input delay line.
        self.hold_steps = max(
            p.structure.nk + p.structure.nb for p in (model.mpc, model.apc, coupled)
        )
        self._held = 0  # consecutive steps with a duty at its hold value
        self._sim: float | None = None

    @property
    def ready(self) -> bool:
        return self._coupled.ready and self._min_rule.ready

    @property
    def on_min_rule(self) -> bool:
        """Whether the next prediction is the min-rule's (a duty held at its MPC or APC value)."""
        return self._held >= self.hold_steps

    def reset(self) -> None:
        self._coupled.reset()
        self._min_rule.reset()
        self._held = 0
        self._sim = None

    def push(self, u_k, y_k: float) -> None:
        pcsv, sol = float(u_k[0]), float(u_k[1])
        held = abs(sol - SOL_HOLD) <= HOLD_TOLERANCE or abs(pcsv - PCSV_HOLD) <= HOLD_TOLERANCE
        self._held = self._held + 1 if held else 0
        self._coupled.push((pcsv, sol), y_k, self._sim)
        self._min_rule.push((pcsv, sol), y_k, self._sim)
        self._sim = None

    def predict_next(self) -> float:
        return self._min_rule.predict_next() if self.on_min_rule else self._coupled.predict_next()

    def simulate_next(self) -> float:
        coupled, paper = self._coupled.simulate_next(), self._min_rule.simulate_next()
        self._sim = paper if self.on_min_rule else coupled
        return self._sim


class CombinedModel:
    """MPC and APC models, and optionally a coupled part, on inputs ``(pcsv_duty, sol_duty)``.

    Without ``coupled`` the model is the paper's min-rule; with it, predictions come
    from :class:`CoupledPredictor` (the coupled part, and the min-rule while a duty is held
    at its MPC or APC value) and :attr:`min_rule` is the paper's combination.
    """

    kind = ModelKind.COMBINED

    def __init__(
        self,
        mpc: DelayModel,
        apc: DelayModel,
        meta: dict | None = None,
        coupled: DelayModel | None = None,
    ) -> None:
        for name, part in (("MPC", mpc), ("APC", apc)):
            if part.structure.n_u != 1:
                raise ConfigError(
                    f"combined model: the {name} part must have one input, has {part.structure.n_u}"
                )
        if abs(mpc.dt - apc.dt) > 1e-12:
            raise ConfigError(
                f"combined model: MPC and APC sample times differ ({mpc.dt} s vs {apc.dt} s)"
            )
        if coupled is not None:
            if coupled.structure.n_u != len(INPUTS):
                raise ConfigError(
                    f"combined model: the coupled part must have {len(INPUTS)} inputs "
                    f"({', '.join(INPUTS)}), has {coupled.structure.n_u}"
                )
            if abs(coupled.dt - mpc.dt) > 1e-12:
                raise ConfigError(
                    "combined model: coupled and MPC sample times differ "
                    f"({coupled.dt} s vs {mpc.dt} s)"
                )
        self.mpc, self.apc, self.coupled = mpc, apc, coupled
        self.meta = dict(meta or {})

    @property
    def dt(self) -> float:
        return self.mpc.dt

    @property
    def n0(self) -> int:
        parts = (self.mpc, self.apc) if self.coupled is None else (self.mpc, self.apc, self.coupled)
        return max(part.n0 for part in parts)

    @property
    def prefilter(self) -> dict | None:
        """The low-pass its training data went through (its parts' ``prefilter`` header), if any."""
        return (self.coupled or self.mpc).meta.get("prefilter")

    @property
    def structure_name(self) -> str:
        """``coupled`` (:data:`~rig.vocab.COUPLED_PART`) or ``min-rule``: what :meth:`predict`
        and :meth:`simulate` run."""
        return MIN_RULE if self.coupled is None else COUPLED_PART

    @property
    def min_rule(self) -> CombinedModel:
        """The paper's Fig. 6 combination of the MPC and APC parts (this model if it is one)."""
        return self if self.coupled is None else CombinedModel(self.mpc, self.apc)

    def predictor(self):
        """Single-step inference (the observer's ``StepPredictor``)."""
        return MinRulePredictor(self) if self.coupled is None else CoupledPredictor(self)

    def _run(self, u: np.ndarray, y: np.ndarray, free_run: bool) -> np.ndarray:
        u = as_inputs(u, 2)
        y = np.asarray(y, dtype=float).reshape(-1)
        n0 = self.n0
        if len(y) < (n0 if free_run else len(u)):
            need = f"{n0} initial" if free_run else str(len(u))
            raise ConfigError(f"combined model: need {need} outputs, got {len(y)}")
        p = self.predictor()
        out = np.empty(len(u))
        out[:n0] = y[:n0]
        for k in range(len(u) - 1):
            p.push(u[k], out[k] if free_run else y[k])
            if k + 1 >= n0:
                out[k + 1] = p.simulate_next() if free_run else p.predict_next()
        return out

    def predict(self, u: np.ndarray, y: np.ndarray) -> np.ndarray:
        """One-step-ahead prediction of P_eff; ``u`` columns are PCSV and SOL duty."""
        return self._run(u, y, free_run=False)

    def simulate(self, u: np.ndarray, y_init: np.ndarray) -> np.ndarray:
        """Free-run simulation of P_eff from the first ``n0`` values of ``y_init``."""
        return self._run(u, y_init, free_run=True)
