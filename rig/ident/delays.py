"""Tapped delay lines, normalisation and the shared one-step / free-run machinery.

Every identified model here is a delay-line model of the form

    y[k] = f(y[k-1], ..., y[k-na], u[k-nk], ..., u[k-nk-nb])

for each input column of ``u`` (``nb`` delay operators give ``nb + 1`` taps).
The regressor is ordered ``[y lags (newest first), input 1 taps, input 2 taps, ...]``
and lives in normalised units (zero mean, unit standard deviation per signal).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from rig.errors import ConfigError

#: A free run without output limits is held within this many training standard deviations
#: of the training mean: a diverged model then reports huge but finite errors, not overflow.
DIVERGENCE_BOUND = 1e3


def data_hash(*arrays: np.ndarray) -> str:
    """sha256 over the float64 bytes of the training arrays."""
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    return h.hexdigest()


@dataclass(frozen=True)
class DelayStructure:
    """Orders of a delay-line model: output delays ``na``, input delays ``nb``, dead time ``nk``."""

    na: int
    nb: int
    nk: int = 1
    n_u: int = 1

    def __post_init__(self) -> None:
        for name in ("na", "nb", "nk", "n_u"):
            if int(getattr(self, name)) != getattr(self, name):
                raise ConfigError(f"delay structure: {name} must be an integer")
        if self.na < 1:
            raise ConfigError(f"delay structure: na (output delays) must be >= 1, got {self.na}")
        if self.nb < 0:
            raise ConfigError(f"delay structure: nb (input delays) must be >= 0, got {self.nb}")
        if self.nk < 1:
            raise ConfigError(f"delay structure: nk (input dead time) must be >= 1, got {self.nk}")
        if self.n_u < 1:
            raise ConfigError(
                f"delay structure: n_u (number of inputs) must be >= 1, got {self.n_u}"
            )

    @property
    def n_taps(self) -> int:
        """Input taps per input channel."""
        return self.nb + 1

    @property
    def d(self) -> int:
        """Length of the regressor vector."""
        return self.na + self.n_u * self.n_taps

    @property
    def n0(self) -> int:
        """First sample index with a complete regressor (earlier samples initialise)."""
        return max(self.na, self.nk + self.nb)

    def to_dict(self) -> dict:
        return {"na": self.na, "nb": self.nb, "nk": self.nk, "n_u": self.n_u}


@dataclass(frozen=True)
class Normalisation:
    """Per-signal affine scaling to zero mean and unit standard deviation."""

    u_mean: np.ndarray
    u_std: np.ndarray
    y_mean: float
    y_std: float

    @classmethod
    def fit(cls, u: np.ndarray, y: np.ndarray) -> Normalisation:
        u_std = u.std(axis=0)
        y_std = float(y.std())
        u_std = np.where(u_std > 1e-12, u_std, 1.0)
        return cls(u.mean(axis=0), u_std, float(y.mean()), y_std if y_std > 1e-12 else 1.0)

    def u(self, u: np.ndarray) -> np.ndarray:
        return (u - self.u_mean) / self.u_std

    def y(self, y: np.ndarray) -> np.ndarray:
        return (y - self.y_mean) / self.y_std

    def y_inverse(self, y_n: np.ndarray) -> np.ndarray:
        return y_n * self.y_std + self.y_mean

    def to_dict(self) -> dict:
        return {
            "u_mean": [float(v) for v in self.u_mean],
            "u_std": [float(v) for v in self.u_std],
            "y_mean": self.y_mean,
            "y_std": self.y_std,
        }

    @classmethod
    def from_dict(cls, d: dict) -> Normalisation:
        return cls(
            np.asarray(d["u_mean"], dtype=float),
            np.asarray(d["u_std"], dtype=float),
            float(d["y_mean"]),
            float(d["y_std"]),
        )


def as_inputs(u: np.ndarray, n_u: int | None = None) -> np.ndarray:
    """``u`` as a float (N, n_u) array; a 1-D array is one input."""
    u = np.asarray(u, dtype=float)
    if u.ndim == 1:
        u = u[:, None]
    if u.ndim != 2:
        raise ConfigError(f"inputs must be an (N, n_u) array, got shape {u.shape}")
    if n_u is not None and u.shape[1] != n_u:
        raise ConfigError(f"model expects {n_u} input column(s), got {u.shape[1]}")
    return u


def check_pair(
    u: np.ndarray, y: np.ndarray, structure: DelayStructure
) -> tuple[np.ndarray, np.ndarray]:
    u = as_inputs(u, structure.n_u)
    y = np.asarray(y, dtype=float).reshape(-1)
    if len(u) != len(y):
        raise ConfigError(f"inputs have {len(u)} samples but the output has {len(y)}")
    if len(y) <= structure.n0 + 1:
        raise ConfigError(
            f"{len(y)} samples are too few for delays (na={structure.na}, nb={structure.nb})"
        )
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        raise ConfigError("inputs or output contain NaN or infinite values")
    return u, y


def input_taps(z: np.ndarray, s: DelayStructure) -> np.ndarray:
    """Input part of every regressor row k = n0 .. N-1, shape (N - n0, n_u * (nb + 1))."""
    n = len(z)
    cols = [
        z[s.n0 - s.nk - j : n - s.nk - j, c] for c in range(z.shape[1]) for j in range(s.n_taps)
    ]
    return np.stack(cols, axis=1)


def output_lags(y: np.ndarray, s: DelayStructure) -> np.ndarray:
    """Output part of every regressor row k = n0 .. N-1, shape (N - n0, na)."""
    n = len(y)
    return np.stack([y[s.n0 - i : n - i] for i in range(1, s.na + 1)], axis=1)


def regressors(z: np.ndarray, y_n: np.ndarray, s: DelayStructure) -> np.ndarray:
    """Full one-step regressor matrix (N - n0, d) from normalised inputs and outputs."""
    return np.hstack([output_lags(y_n, s), input_taps(z, s)])


class DelayPredictor:
    """Single-step inference with delay lines, for the observer's per-frame path.

    Call :meth:`push` once per step with the input applied and the output measured
    at that step, then :meth:`predict_next` (one-step-ahead, from measured outputs)
    and/or :meth:`simulate_next` (free run, from the model's own past outputs).
    Nothing is allocated per step beyond a few small numpy temporaries.
    """

    def __init__(
        self,
        f: Callable[[np.ndarray], float],
        structure: DelayStructure,
        norm: Normalisation,
        input_map: Callable[[np.ndarray], np.ndarray] | None = None,
        limits: tuple[float, float] | None = None,
    ) -> None:
        self._f = f
        self.structure = s = structure
        self._u_mean, self._u_std = norm.u_mean.copy(), norm.u_std.copy()
        self._y_mean, self._y_std = norm.y_mean, norm.y_std
        self._map = input_map
        if limits is None:
            half = DIVERGENCE_BOUND * norm.y_std
            limits = (norm.y_mean - half, norm.y_mean + half)
        self._lo, self._hi = limits
        # Input history of depth nk + nb per channel; taps are its last nb + 1 rows.
        self._uhist = np.zeros((s.nk + s.nb, s.n_u))
        self._x_meas = np.zeros(s.d)
        self._x_sim = np.zeros(s.d)
        self._count = 0
        self._pending: float | None = None

    @property
    def ready(self) -> bool:
        """True once the delay lines hold enough samples to predict."""
        return self._count >= self.structure.n0

    def reset(self) -> None:
        """Forget all history (after a gap); :attr:`ready` stays False until refilled."""
        self._uhist[:] = 0.0
        self._x_meas[:] = 0.0
        self._x_sim[:] = 0.0
        self._count = 0
        self._pending = None

    def push(self, u_k, y_k: float, y_sim_k: float | None = None) -> None:
        """Append step k: the input applied at k and the output measured at k.

        ``y_sim_k`` overrides the value fed back into the free-run delay line (by
        default the last :meth:`simulate_next` result), as the combined model does.
        """
        s = self.structure
        z = (np.asarray(u_k, dtype=float).reshape(s.n_u) - self._u_mean) / self._u_std
        if self._map is not None:
            z = self._map(z)
        h = self._uhist
        h[1:] = h[:-1]
        h[0] = z
        yn = (y_k - self._y_mean) / self._y_std
        na = s.na
        xm, xs = self._x_meas, self._x_sim
        xm[1:na] = xm[: na - 1]
        xm[0] = yn
        xs[1:na] = xs[: na - 1]
        if self._count < s.n0:
            xs[0] = yn
        elif y_sim_k is not None:
            xs[0] = (y_sim_k - self._y_mean) / self._y_std
        elif self._pending is not None:
            xs[0] = self._pending
        else:
            xs[0] = yn
        self._pending = None
        self._count += 1
        # Taps u[k+1-nk-j], j = 0..nb, for the prediction of y[k+1].
        taps = h[s.nk - 1 : s.nk + s.nb].T.reshape(-1)
        xm[na:] = taps
        xs[na:] = taps

    def _out(self, yn: float) -> float:
        y = yn * self._y_std + self._y_mean
        return min(max(y, self._lo), self._hi)

    def predict_next(self) -> float:
        """One-step-ahead prediction of y[k+1] from measured outputs up to k."""
        return self._out(self._f(self._x_meas))

    def simulate_next(self) -> float:
        """Free-run prediction of y[k+1], fed back into the simulated delay line."""
        y = self._out(self._f(self._x_sim))
        self._pending = (y - self._y_mean) / self._y_std
        return y


class DelayModel:
    """Base of the identified models: a static map ``f`` on the normalised regressor."""

    kind = "delay"

    def __init__(
        self,
        structure: DelayStructure,
        norm: Normalisation,
        dt: float,
        output_limits: tuple[float, float] | None = None,
        meta: dict | None = None,
    ) -> None:
        self.structure = structure
        self.norm = norm
        self.dt = float(dt)
        self.output_limits = (
            None if output_limits is None else (float(output_limits[0]), float(output_limits[1]))
        )
        self.meta = dict(meta or {})

    @property
    def n0(self) -> int:
        return self.structure.n0

    # Subclasses implement these two on normalised quantities.
    def f_rows(self, x: np.ndarray) -> np.ndarray:
        """Normalised output for each regressor row of ``x`` (M, d)."""
        raise NotImplementedError

    def f_one(self, x: np.ndarray) -> float:
        """Normalised output for one regressor vector (d,)."""
        return float(self.f_rows(x[None, :])[0])

    def input_map(self, z: np.ndarray) -> np.ndarray:
        """Static map applied to normalised inputs before the delay line (identity here)."""
        return z

    def _clip(self, y: np.ndarray) -> np.ndarray:
        if self.output_limits is None:
            return y
        return np.clip(y, *self.output_limits)

    def _inputs(self, u: np.ndarray) -> np.ndarray:
        z = self.norm.u(as_inputs(u, self.structure.n_u))
        return self.input_map(z)

    def predict(self, u: np.ndarray, y: np.ndarray) -> np.ndarray:
        """One-step-ahead prediction; the first ``n0`` samples are copied from ``y``."""
        u, y = check_pair(u, y, self.structure)
        x = regressors(self._inputs(u), self.norm.y(y), self.structure)
        yhat = y.copy()
        yhat[self.n0 :] = self._clip(self.norm.y_inverse(self.f_rows(x)))
        return yhat

    def simulate(self, u: np.ndarray, y_init: np.ndarray) -> np.ndarray:
        """Free-run simulation over ``u`` from the first ``n0`` values of ``y_init``."""
        u = as_inputs(u, self.structure.n_u)
        y_init = np.asarray(y_init, dtype=float).reshape(-1)
        n0 = self.n0
        if len(y_init) < n0:
            raise ConfigError(f"free-run simulation needs {n0} initial outputs, got {len(y_init)}")
        p = self.predictor()
        out = np.empty(len(u))
        out[:n0] = y_init[:n0]
        for k in range(len(u) - 1):
            p.push(u[k], out[k])
            if k + 1 >= n0:
                out[k + 1] = p.simulate_next()
        return out

    def predictor(self) -> DelayPredictor:
        """Fast single-step inference object with its own delay lines."""
        mapper = None if type(self).input_map is DelayModel.input_map else self.input_map
        return DelayPredictor(self.f_one, self.structure, self.norm, mapper, self.output_limits)
