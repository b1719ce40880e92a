"""The paper's input-output RNN (NARX): delay lines, one sigmoid hidden layer, linear output."""

from __future__ import annotations

import numpy as np

from rig.errors import ConfigError
from rig.ident.delays import DelayModel, DelayStructure, Normalisation


def _sigmoid(a: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * a))


class NarxModel(DelayModel):
    """``y_n[k] = w2 . sigmoid(W1 x_n[k] + b1) + b2`` on the normalised regressor ``x_n``."""

    kind = "narx"

    def __init__(
        self,
        structure: DelayStructure,
        norm: Normalisation,
        dt: float,
        W1: np.ndarray,
        b1: np.ndarray,
        w2: np.ndarray,
        b2: float,
        output_limits: tuple[float, float] | None = None,
        meta: dict | None = None,
    ) -> None:
        super().__init__(structure, norm, dt, output_limits, meta)
        self.W1 = np.ascontiguousarray(W1, dtype=float)
        self.b1 = np.ascontiguousarray(b1, dtype=float).reshape(-1)
        self.w2 = np.ascontiguousarray(w2, dtype=float).reshape(-1)
        self.b2 = float(b2)
        # sigmoid(a) = (1 + tanh(a / 2)) / 2, so the output is w2 . tanh(a / 2) / 2 + this.
        self._offset = 0.5 * float(self.w2.sum()) + self.b2
        h = self.W1.shape[0]
        if self.W1.shape != (h, structure.d) or self.b1.shape != (h,) or self.w2.shape != (h,):
            raise ConfigError(
                f"NARX weights do not match the delays: W1 {self.W1.shape}, b1 {self.b1.shape}, "
                f"w2 {self.w2.shape} for regressor length {structure.d}"
            )

    @property
    def hidden(self) -> int:
        return self.W1.shape[0]

    @property
    def theta(self) -> np.ndarray:
        """All weights as one vector ``[W1 (row-major), b1, w2, b2]``."""
        return np.concatenate([self.W1.reshape(-1), self.b1, self.w2, [self.b2]])

    @classmethod
    def from_theta(
        cls,
        theta: np.ndarray,
        hidden: int,
        structure: DelayStructure,
        norm: Normalisation,
        dt: float,
        output_limits=None,
        meta=None,
    ) -> NarxModel:
        W1, b1, w2, b2 = split_theta(np.asarray(theta, dtype=float), hidden, structure.d)
        return cls(structure, norm, dt, W1, b1, w2, float(b2), output_limits, meta)

    def f_rows(self, x: np.ndarray) -> np.ndarray:
        return _sigmoid(x @ self.W1.T + self.b1) @ self.w2 + self.b2

    def f_one(self, x: np.ndarray) -> float:
        a = np.dot(self.W1, x)
        a += self.b1
        a *= 0.5
        return 0.5 * float(np.dot(self.w2, np.tanh(a))) + self._offset


def n_params(hidden: int, d: int) -> int:
    return hidden * d + 2 * hidden + 1


def split_theta(theta, hidden: int, d: int):
    """Views ``(W1, b1, w2, b2)`` of a flat parameter vector (numpy or torch)."""
    i = hidden * d
    return (
        theta[:i].reshape(hidden, d),
        theta[i : i + hidden],
        theta[i + hidden : i + 2 * hidden],
        theta[i + 2 * hidden],
    )
