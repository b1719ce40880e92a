"""Baselines on the same data and delays: linear ARX and Hammerstein, by least squares and by
output error.

Least squares fits the one-step (equation) error; on smooth 10 ms data that gives
near-perfect one-step predictions from models whose free run is unstable. The
output-error (OE) fits refit the same linear part on the free-run error instead,
so the free-run comparison with the networks is against a linear model that
simulates.
"""

from __future__ import annotations

import numpy as np

from rig.errors import ConfigError
from rig.ident.delays import (
    DelayModel,
    DelayStructure,
    Normalisation,
    as_inputs,
    check_pair,
    data_hash,
    input_taps,
    regressors,
)
from rig.vocab import STEP_S

#: Evaluations of the free-run error the output-error fit may spend.
OE_MAX_EVALUATIONS = 4000


class ArxModel(DelayModel):
    """``y_n[k] = theta . x_n[k] + c``: the pure linear model."""

    kind = "arx"

    def __init__(
        self,
        structure: DelayStructure,
        norm: Normalisation,
        dt: float,
        theta: np.ndarray,
        c: float,
        output_limits=None,
        meta=None,
    ) -> None:
        super().__init__(structure, norm, dt, output_limits, meta)
        self.theta = np.ascontiguousarray(theta, dtype=float).reshape(-1)
        self.c = float(c)
        if self.theta.shape != (structure.d,):
            raise ConfigError(
                f"ARX coefficients have shape {self.theta.shape}, delays need ({structure.d},)"
            )

    def f_rows(self, x: np.ndarray) -> np.ndarray:
        return x @ self.theta + self.c

    def f_one(self, x: np.ndarray) -> float:
        return float(np.dot(self.theta, x)) + self.c


class HammersteinModel(ArxModel):
    """A static piecewise-linear map of each input, followed by ARX.

    ``g_j(u) = gain_j[0] u + sum_m gain_j[m] max(0, u - knot_j[m])`` on the normalised input.
    """

    kind = "hammerstein"

    def __init__(
        self,
        structure,
        norm,
        dt,
        theta,
        c,
        knots: np.ndarray,
        gains: np.ndarray,
        output_limits=None,
        meta=None,
    ) -> None:
        super().__init__(structure, norm, dt, theta, c, output_limits, meta)
        self.knots = np.asarray(knots, dtype=float).reshape(structure.n_u, -1)
        self.gains = np.asarray(gains, dtype=float).reshape(structure.n_u, -1)
        if self.gains.shape[1] != self.knots.shape[1] + 1:
            raise ConfigError(
                f"Hammerstein gains {self.gains.shape} do not match knots {self.knots.shape}"
            )

    def input_map(self, z: np.ndarray) -> np.ndarray:
        return np.einsum("...jm,jm->...j", _basis(z, self.knots), self.gains)


def _basis(z: np.ndarray, knots: np.ndarray) -> np.ndarray:
    """Piecewise-linear basis ``[z, max(0, z - knot_1), ...]`` per input: (..., n_u, 1 + K)."""
    hinge = np.maximum(0.0, z[..., :, None] - knots)
    return np.concatenate([z[..., :, None], hinge], axis=-1)


def _lstsq(x: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, float]:
    a = np.hstack([x, np.ones((len(x), 1))])
    sol, *_ = np.linalg.lstsq(a, t, rcond=None)
    return sol[:-1], float(sol[-1])


def _prepare(u, y, na, nb, nk):
    u = as_inputs(u)
    structure = DelayStructure(na, nb, nk, u.shape[1])
    u, y = check_pair(u, y, structure)
    return structure, u, y, Normalisation.fit(u, y)


def fit_arx(
    u: np.ndarray,
    y: np.ndarray,
    na: int,
    nb: int,
    nk: int = 1,
    dt: float = STEP_S,
    output_limits=None,
) -> ArxModel:
    """Least-squares ARX with the given delays."""
    structure, u, y, norm = _prepare(u, y, na, nb, nk)
    yn = norm.y(y)
    theta, c = _lstsq(regressors(norm.u(u), yn, structure), yn[structure.n0 :])
    meta = {"train_sha256": data_hash(u, y), "n_train": len(y)}
    return ArxModel(structure, norm, dt, theta, c, output_limits, meta)


def fit_hammerstein(
    u: np.ndarray,
    y: np.ndarray,
    na: int,
    nb: int,
    nk: int = 1,
    dt: float = STEP_S,
    n_knots: int = 6,
    output_limits=None,
) -> HammersteinModel:
    """Hammerstein model by Bai's over-parametrisation: relaxed least squares on the
    basis expansion of every input tap, a rank-1 (SVD) split of each input's
    coefficient block into FIR gains times a static map, then ARX refitted on the
    mapped inputs."""
    structure, u, y, norm = _prepare(u, y, na, nb, nk)
    z, yn = norm.u(u), norm.y(y)
    s = structure
    knots = np.stack(
        [np.quantile(z[:, j], np.linspace(0, 1, n_knots + 2)[1:-1]) for j in range(s.n_u)]
    )
    phi = _basis(z, knots)  # (N, n_u, M)
    M = phi.shape[2]
    # Relaxed problem: each (input, basis function) pair is its own input channel.
    relaxed = DelayStructure(s.na, s.nb, s.nk, s.n_u * M)
    x = regressors(phi.reshape(len(z), -1), yn, relaxed)
    theta, _ = _lstsq(x, yn[s.n0 :])
    blocks = theta[s.na :].reshape(s.n_u, M, s.n_taps)
    gains = np.empty((s.n_u, M))
    for j in range(s.n_u):
        _, _, right = np.linalg.svd(blocks[j].T, full_matrices=False)  # rows of (taps, M)
        gains[j] = right[0] if right[0, 0] >= 0 else -right[0]
    model = HammersteinModel(s, norm, dt, np.zeros(s.d), 0.0, knots, gains, output_limits)
    theta, c = _lstsq(regressors(model.input_map(z), yn, s), yn[s.n0 :])
    meta = {"train_sha256": data_hash(u, y), "n_train": len(y), "n_knots": n_knots}
    return HammersteinModel(s, norm, dt, theta, c, knots, gains, output_limits, meta)


def _free_run_n(
    theta: np.ndarray, c: float, v_taps: np.ndarray, y0: np.ndarray, s: DelayStructure
) -> np.ndarray:
    """Normalised free run of the linear part from outputs ``y0`` (the first ``n0``): n0..N-1."""
    from scipy import signal

    a = np.r_[1.0, -theta[: s.na]]
    zi = signal.lfiltic([1.0], a, y0[::-1][: s.na])
    return signal.lfilter([1.0], a, v_taps @ theta[s.na :] + c, zi=zi)[0]


def refit_output_error(model: ArxModel, u: np.ndarray, y: np.ndarray) -> ArxModel:
    """The model's linear part refitted on free-run error (scipy ``least_squares``, LM).

    It starts from the least-squares FIR part (no output feedback), which is stable,
    not from the ARX coefficients, whose free run may diverge. A Hammerstein model
    keeps its static input map. Returns a new model of the same class.
    """
    from scipy import optimize

    s, norm = model.structure, model.norm
    u, y = check_pair(as_inputs(u, s.n_u), y, s)
    yn = norm.y(y)
    taps = input_taps(model.input_map(norm.u(u)), s)
    fir, c0 = _lstsq(taps, yn[s.n0 :])
    start = np.concatenate([np.zeros(s.na), fir, [c0]])

    def residuals(p: np.ndarray) -> np.ndarray:
        with np.errstate(over="ignore", invalid="ignore"):
            r = _free_run_n(p[:-1], p[-1], taps, yn[: s.n0], s) - yn[s.n0 :]
        return np.nan_to_num(r, nan=1e6, posinf=1e6, neginf=-1e6)

    sol = optimize.least_squares(residuals, start, method="lm", max_nfev=OE_MAX_EVALUATIONS)
    meta = {
        **model.meta,
        "fit": "output error",
        "oe_evaluations": int(sol.nfev),
        "oe_status": int(sol.status),
    }
    if isinstance(model, HammersteinModel):
        return HammersteinModel(
            s,
            norm,
            model.dt,
            sol.x[:-1],
            sol.x[-1],
            model.knots,
            model.gains,
            model.output_limits,
            meta,
        )
    return ArxModel(s, norm, model.dt, sol.x[:-1], sol.x[-1], model.output_limits, meta)
