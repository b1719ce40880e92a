"""Baselines on the same data and delays: linear ARX and Hammerstein, both by least squares."""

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
    regressors,
)


class ArxModel(DelayModel):
    """``y_n[k] = theta . x_n[k] + c``: the pure linear model."""

    kind = "arx"

    def __init__(self, structure: DelayStructure, norm: Normalisation, dt: float, theta: np.ndarray, c: float,
                 output_limits=None, meta=None) -> None:
        super().__init__(structure, norm, dt, output_limits, meta)
        self.theta = np.ascontiguousarray(theta, dtype=float).reshape(-1)
        self.c = float(c)
        if self.theta.shape != (structure.d,):
            raise ConfigError(f"ARX coefficients have shape {self.theta.shape}, delays need ({structure.d},)")

    def f_rows(self, x: np.ndarray) -> np.ndarray:
        return x @ self.theta + self.c

    def f_one(self, x: np.ndarray) -> float:
        return float(np.dot(self.theta, x)) + self.c


class HammersteinModel(ArxModel):
    """A static piecewise-linear map of each input, followed by ARX.

    ``g_j(u) = gain_j[0] u + sum_m gain_j[m] max(0, u - knot_j[m])`` on the normalised input.
    """

    kind = "hammerstein"

    def __init__(self, structure, norm, dt, theta, c, knots: np.ndarray, gains: np.ndarray,
                 output_limits=None, meta=None) -> None:
        super().__init__(structure, norm, dt, theta, c, output_limits, meta)
        self.knots = np.asarray(knots, dtype=float).reshape(structure.n_u, -1)
        self.gains = np.asarray(gains, dtype=float).reshape(structure.n_u, -1)
        if self.gains.shape[1] != self.knots.shape[1] + 1:
            raise ConfigError(f"Hammerstein gains {self.gains.shape} do not match knots {self.knots.shape}")

    def input_map(self, z: np.ndarray) -> np.ndarray:
        return np.einsum("...jm,jm->...j", _basis(z, self.knots), self.gains)


def _basis(z: np.ndarray, knots: np.ndarray) -> np.ndarray:
    """Piecewise-linear basis ``[z, max(0, z - knot_1), ...]`` per input: shape (..., n_u, 1 + K)."""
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


def fit_arx(u: np.ndarray, y: np.ndarray, na: int, nb: int, nk: int = 1, dt: float = 0.01,
            output_limits=None) -> ArxModel:
    """Least-squares ARX with the given delays."""
    structure, u, y, norm = _prepare(u, y, na, nb, nk)
    yn = norm.y(y)
    theta, c = _lstsq(regressors(norm.u(u), yn, structure), yn[structure.n0 :])
    meta = {"train_sha256": data_hash(u, y), "n_train": int(len(y))}
    return ArxModel(structure, norm, dt, theta, c, output_limits, meta)


def fit_hammerstein(u: np.ndarray, y: np.ndarray, na: int, nb: int, nk: int = 1, dt: float = 0.01,
                    n_knots: int = 6, output_limits=None) -> HammersteinModel:
    """Hammerstein model by Bai's over-parametrisation: relaxed least squares on the
    basis expansion of every input tap, a rank-1 (SVD) split of each input's
    coefficient block into FIR gains times a static map, then ARX refitted on the
    mapped inputs."""
    structure, u, y, norm = _prepare(u, y, na, nb, nk)
    z, yn = norm.u(u), norm.y(y)
    s = structure
    knots = np.stack([np.quantile(z[:, j], np.linspace(0, 1, n_knots + 2)[1:-1]) for j in range(s.n_u)])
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
    meta = {"train_sha256": data_hash(u, y), "n_train": int(len(y)), "n_knots": n_knots}
    return HammersteinModel(s, norm, dt, theta, c, knots, gains, output_limits, meta)
