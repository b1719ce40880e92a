"""The observer's compiled per-step path for a combined model whose parts are NARX networks.

:func:`compiled_predictor` returns a :class:`~rig.observer.core.StepPredictor` that
computes exactly what :meth:`rig.ident.CombinedModel.predictor` computes (the gate,
the min-rule with its MPC warm-up and supply-level feedback, the coupled part), with
every network's weights and delay lines in one flat float64 array and each call one
numba function. A network whose output the gate does not use at this step is not
evaluated; its delay lines are still pushed, and the value it would have fed back is
one its next push overrides, so the state stays the reference implementation's.

The kernels are compiled (or loaded from numba's cache) when the first predictor of a
kind is made, on a copy of its state, so the first frame never waits for the compiler.

Every numba function lives in this one module on purpose: numba's on-disk cache
(``cache=True``) only notices edits to the file that defines a cached function.
"""

from __future__ import annotations

import copy
import logging
import math
import time
from collections.abc import Sequence
from typing import cast

import numpy as np
from numba import njit

from rig.ident.combined import WARMUP_MAX_STEPS, WARMUP_TOLERANCE, CombinedModel
from rig.ident.delays import DIVERGENCE_BOUND
from rig.ident.narx import NarxModel
from rig.profiles.presets import HOLD_TOLERANCE, PCSV_HOLD, SOL_HOLD

log = logging.getLogger("rig.observer")

# Layout table T: per network (MPC 0, APC 1, coupled 2) NET ints, then the gate's block.
NET = 16
NA, NB, NK, NU, HID, D, N0, W1, B1, W2, UMEAN, USTD, UHIST, XM, XS, SC = range(NET)
# Per-network scalars at SC.
Y_MEAN, Y_STD, LO, HI, OFFSET, COUNT, PENDING, HAS_PENDING = range(8)
GATE = 3 * NET
# The combined predictor's scalars in F from T[GATE] on.
(
    LEVEL_ONE,
    LEVEL_SIM,
    MR_SIM,
    MR_HAS_SIM,
    MR_COUNT,
    MR_N0,
    MPC_LO,
    MPC_HI,
    HELD,
    HOLD_STEPS,
    CP_SIM,
    CP_HAS_SIM,
    SOL_HOLD_AT,
    PCSV_HOLD_AT,
    HOLD_TOL,
    WARM_TOL,
    WARM_MAX,
) = range(17)
N_GATE = 17


@njit(cache=True)
def _f(F, T, j, x):  # the network's output (normalised) on regressor x (XM or XS)
    b = j * NET
    h, d = T[b + HID], T[b + D]
    w1, b1, w2, xo = T[b + W1], T[b + B1], T[b + W2], T[b + x]
    acc = 0.0
    for r in range(h):
        a = 0.0
        row = w1 + r * d
        for c in range(d):
            a += F[row + c] * F[xo + c]
        a += F[b1 + r]
        acc += F[w2 + r] * math.tanh(0.5 * a)
    return 0.5 * acc + F[T[b + SC] + OFFSET]


@njit(cache=True)
def _out(F, T, j, yn):  # de-normalised and limited, as DelayPredictor._out
    sc = T[j * NET + SC]
    y = yn * F[sc + Y_STD] + F[sc + Y_MEAN]
    lo, hi = F[sc + LO], F[sc + HI]
    y = lo if lo > y else y
    return hi if hi < y else y


@njit(cache=True)
def _predict(F, T, j):
    return _out(F, T, j, _f(F, T, j, XM))


@njit(cache=True)
def _simulate(F, T, j):
    sc = T[j * NET + SC]
    y = _out(F, T, j, _f(F, T, j, XS))
    F[sc + PENDING] = (y - F[sc + Y_MEAN]) / F[sc + Y_STD]
    F[sc + HAS_PENDING] = 1.0
    return y


@njit(cache=True)
def _push(F, T, j, u0, u1, y, has_ysim, ysim):  # DelayPredictor.push
    b = j * NET
    na, nb, nk, nu = T[b + NA], T[b + NB], T[b + NK], T[b + NU]
    sc, uh, xm, xs = T[b + SC], T[b + UHIST], T[b + XM], T[b + XS]
    rows = nk + nb
    for r in range(rows - 1, 0, -1):
        for c in range(nu):
            F[uh + r * nu + c] = F[uh + (r - 1) * nu + c]
    for c in range(nu):
        u = u0 if c == 0 else u1
        F[uh + c] = (u - F[T[b + UMEAN] + c]) / F[T[b + USTD] + c]
    y_mean, y_std = F[sc + Y_MEAN], F[sc + Y_STD]
    yn = (y - y_mean) / y_std
    for i in range(na - 1, 0, -1):
        F[xm + i] = F[xm + i - 1]
        F[xs + i] = F[xs + i - 1]
    F[xm] = yn
    if F[sc + COUNT] < T[b + N0]:
        F[xs] = yn
    elif has_ysim:
        F[xs] = (ysim - y_mean) / y_std
    elif F[sc + HAS_PENDING] != 0.0:
        F[xs] = F[sc + PENDING]
    else:
        F[xs] = yn
    F[sc + HAS_PENDING] = 0.0
    F[sc + COUNT] += 1.0
    for c in range(nu):
        for t in range(nb + 1):
            tap = F[uh + (nk - 1 + t) * nu + c]
            F[xm + na + c * (nb + 1) + t] = tap
            F[xs + na + c * (nb + 1) + t] = tap


@njit(cache=True)
def _reset(F, T, j):
    b = j * NET
    rows = (T[b + NK] + T[b + NB]) * T[b + NU]
    F[T[b + UHIST] : T[b + UHIST] + rows] = 0.0
    F[T[b + XM] : T[b + XM] + T[b + D]] = 0.0
    F[T[b + XS] : T[b + XS] + T[b + D]] = 0.0
    F[T[b + SC] + COUNT] = 0.0
    F[T[b + SC] + HAS_PENDING] = 0.0


@njit(cache=True)
def mr_push(F, T, pcsv, sol, y, has_ysim, ysim):  # MinRulePredictor.push
    g = T[GATE]
    if F[g + MR_COUNT] == 0.0:  # warm the MPC part up to its level at this PCSV duty
        lo, hi = F[g + MPC_LO], F[g + MPC_HI]
        level = y if lo <= y <= hi else hi
        for _ in range(int(F[g + WARM_MAX])):
            _push(F, T, 0, pcsv, 0.0, level, True, level)
            previous = level
            level = _simulate(F, T, 0)
            if abs(level - previous) < F[g + WARM_TOL]:
                break
        F[g + LEVEL_ONE] = level
        F[g + LEVEL_SIM] = level
    if F[T[NET + SC] + COUNT] >= T[NET + N0]:
        limiting = F[g + LEVEL_ONE] < _predict(F, T, 1)
    else:
        limiting = F[g + MPC_LO] <= y <= F[g + MPC_HI]
    fed = y if limiting else F[g + LEVEL_ONE]
    _push(F, T, 0, pcsv, 0.0, fed, True, F[g + LEVEL_SIM])
    F[g + LEVEL_ONE] = _predict(F, T, 0)
    F[g + LEVEL_SIM] = _simulate(F, T, 0)
    if has_ysim:
        _push(F, T, 1, sol, 0.0, y, True, ysim)
    else:
        _push(F, T, 1, sol, 0.0, y, F[g + MR_HAS_SIM] != 0.0, F[g + MR_SIM])
    F[g + MR_HAS_SIM] = 0.0
    F[g + MR_COUNT] += 1.0


@njit(cache=True)
def mr_predict(F, T):
    a, level = _predict(F, T, 1), F[T[GATE] + LEVEL_ONE]
    return level if level < a else a


@njit(cache=True)
def mr_simulate(F, T):
    g = T[GATE]
    a, level = _simulate(F, T, 1), F[g + LEVEL_SIM]
    y = level if level < a else a
    F[g + MR_SIM] = y
    F[g + MR_HAS_SIM] = 1.0
    return y


@njit(cache=True)
def mr_reset(F, T):
    _reset(F, T, 0)
    _reset(F, T, 1)
    F[T[GATE] + MR_HAS_SIM] = 0.0
    F[T[GATE] + MR_COUNT] = 0.0


@njit(cache=True)
def cp_push(F, T, pcsv, sol, y):  # CoupledPredictor.push
    g = T[GATE]
    tol = F[g + HOLD_TOL]
    held = abs(sol - F[g + SOL_HOLD_AT]) <= tol or abs(pcsv - F[g + PCSV_HOLD_AT]) <= tol
    F[g + HELD] = F[g + HELD] + 1.0 if held else 0.0
    has_sim, sim = F[g + CP_HAS_SIM] != 0.0, F[g + CP_SIM]
    _push(F, T, 2, pcsv, sol, y, has_sim, sim)
    mr_push(F, T, pcsv, sol, y, has_sim, sim)
    F[g + CP_HAS_SIM] = 0.0


@njit(cache=True)
def cp_predict(F, T):
    if F[T[GATE] + HELD] >= F[T[GATE] + HOLD_STEPS]:
        return mr_predict(F, T)
    return _predict(F, T, 2)


@njit(cache=True)
def cp_simulate(F, T):
    g = T[GATE]
    # The branch the gate does not take is not evaluated: its only effect would be a
    # feedback value that the next push overrides with the one returned here.
    y = mr_simulate(F, T) if F[g + HELD] >= F[g + HOLD_STEPS] else _simulate(F, T, 2)
    F[g + CP_SIM] = y
    F[g + CP_HAS_SIM] = 1.0
    return y


@njit(cache=True)
def cp_reset(F, T):
    _reset(F, T, 2)
    mr_reset(F, T)
    F[T[GATE] + HELD] = 0.0
    F[T[GATE] + CP_HAS_SIM] = 0.0


def _layout(model: CombinedModel) -> tuple[np.ndarray, np.ndarray]:
    """The flat float array (weights, delay lines, scalars) and its int layout table."""
    parts = [cast(NarxModel | None, p) for p in (model.mpc, model.apc, model.coupled)]
    table = np.zeros(GATE + 1, dtype=np.int64)
    chunks: list[np.ndarray] = []
    size = 0

    def put(values: np.ndarray) -> int:
        nonlocal size
        at = size
        chunks.append(np.asarray(values, dtype=np.float64).reshape(-1))
        size += chunks[-1].size
        return at

    for j, part in enumerate(parts):
        if part is None:  # no coupled part: a one-unit network that is never evaluated
            continue
        s, norm = part.structure, part.norm
        b = j * NET
        table[b + NA], table[b + NB], table[b + NK], table[b + NU] = s.na, s.nb, s.nk, s.n_u
        table[b + HID], table[b + D], table[b + N0] = part.hidden, s.d, s.n0
        table[b + W1], table[b + B1], table[b + W2] = put(part.W1), put(part.b1), put(part.w2)
        table[b + UMEAN], table[b + USTD] = put(norm.u_mean), put(norm.u_std)
        table[b + UHIST] = put(np.zeros((s.nk + s.nb) * s.n_u))
        table[b + XM], table[b + XS] = put(np.zeros(s.d)), put(np.zeros(s.d))
        lo, hi = part.output_limits or (
            norm.y_mean - DIVERGENCE_BOUND * norm.y_std,
            norm.y_mean + DIVERGENCE_BOUND * norm.y_std,
        )
        scalars = np.zeros(8)
        offset = 0.5 * float(part.w2.sum()) + part.b2  # as NarxModel.f_one
        scalars[[Y_MEAN, Y_STD, LO, HI, OFFSET]] = norm.y_mean, norm.y_std, lo, hi, offset
        table[b + SC] = put(scalars)
    gate = np.zeros(N_GATE)
    limits = model.mpc.output_limits
    if limits is None:
        n = model.mpc.norm
        limits = (n.y_mean - 5 * n.y_std, n.y_mean + 5 * n.y_std)
    gate[[MR_N0, MPC_LO, MPC_HI]] = model.n0, limits[0], limits[1]
    if model.coupled is not None:
        gate[HOLD_STEPS] = max(
            p.structure.nk + p.structure.nb for p in (model.mpc, model.apc, model.coupled)
        )
    gate[[SOL_HOLD_AT, PCSV_HOLD_AT, HOLD_TOL]] = SOL_HOLD, PCSV_HOLD, HOLD_TOLERANCE
    gate[[WARM_TOL, WARM_MAX]] = WARMUP_TOLERANCE, WARMUP_MAX_STEPS
    table[GATE] = put(gate)
    return np.concatenate(chunks), table


class CompiledMinRulePredictor:
    """:class:`rig.ident.combined.MinRulePredictor`, compiled (NARX parts only)."""

    def __init__(self, model: CombinedModel) -> None:
        self._f, self._i = _layout(model)
        self.n0 = model.n0
        self._count_at = int(self._i[GATE]) + MR_COUNT

    @property
    def ready(self) -> bool:
        return self._f[self._count_at] >= self.n0

    def reset(self) -> None:
        mr_reset(self._f, self._i)

    def push(self, u_k: Sequence[float], y_k: float) -> None:
        mr_push(self._f, self._i, float(u_k[0]), float(u_k[1]), float(y_k), False, 0.0)

    def predict_next(self) -> float:
        return mr_predict(self._f, self._i)

    def simulate_next(self) -> float:
        return mr_simulate(self._f, self._i)


class CompiledCoupledPredictor(CompiledMinRulePredictor):
    """:class:`rig.ident.combined.CoupledPredictor`, compiled (NARX parts only)."""

    def __init__(self, model: CombinedModel) -> None:
        super().__init__(model)
        assert model.coupled is not None
        coupled = model.coupled.structure
        self._coupled_count_at = int(self._i[2 * NET + SC]) + COUNT
        self._coupled_n0 = coupled.n0
        gate = int(self._i[GATE])
        self._held_at, self.hold_steps = gate + HELD, int(self._f[gate + HOLD_STEPS])

    @property
    def ready(self) -> bool:
        f = self._f
        return f[self._coupled_count_at] >= self._coupled_n0 and f[self._count_at] >= self.n0

    @property
    def on_min_rule(self) -> bool:
        return self._f[self._held_at] >= self.hold_steps

    def reset(self) -> None:
        cp_reset(self._f, self._i)

    def push(self, u_k: Sequence[float], y_k: float) -> None:
        cp_push(self._f, self._i, float(u_k[0]), float(u_k[1]), float(y_k))

    def predict_next(self) -> float:
        return cp_predict(self._f, self._i)

    def simulate_next(self) -> float:
        return cp_simulate(self._f, self._i)


def _warm_up(predictor: CompiledMinRulePredictor) -> None:
    """Compile every kernel (or load numba's cache) on a copy of the state, so that the first
    frame does not wait for the compiler."""
    started = time.perf_counter()
    scratch = copy.copy(predictor)
    scratch._f = predictor._f.copy()
    scratch.push((20.0, 50.0), 3.0)
    scratch.predict_next()
    scratch.simulate_next()
    scratch.reset()
    seconds = time.perf_counter() - started
    if seconds > 1.0:
        log.info("compiled the observer's kernels in %.1f s (cached for later starts)", seconds)
    _compiled.add(type(predictor))


#: Predictor classes whose kernels this process has compiled.
_compiled: set[type] = set()


def compiled_predictor(model: object) -> CompiledMinRulePredictor | None:
    """The compiled predictor of ``model`` (a combined model of NARX parts), else ``None``."""
    if not isinstance(model, CombinedModel):
        return None
    parts = [model.mpc, model.apc] + ([] if model.coupled is None else [model.coupled])
    if not all(type(part) is NarxModel for part in parts):
        return None
    predictor = (
        CompiledMinRulePredictor(model)
        if model.coupled is None
        else CompiledCoupledPredictor(model)
    )
    if type(predictor) not in _compiled:
        _warm_up(predictor)
    return predictor
