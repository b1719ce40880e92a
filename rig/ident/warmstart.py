"""Warm starts: a trained network re-expressed as the starting point of a larger one."""

from __future__ import annotations

import numpy as np

from rig.errors import ConfigError
from rig.ident.delays import DelayStructure, Normalisation
from rig.ident.narx import NarxModel
from rig.ident.train import Initialiser


def apc_warm_start(apc: NarxModel) -> Initialiser:
    """Start the coupled part from the APC network: the same function of SOL duty at any PCSV duty.

    The APC weights are re-expressed in the coupled part's normalisation; the PCSV taps, the delays
    the APC lacks and the output weights of further hidden units start at zero (their input weights
    small and random), so training begins at the APC's fit and only has to learn the coupling.
    """
    s0, n0 = apc.structure, apc.norm

    def init(
        norm: Normalisation, structure: DelayStructure, hidden: int, rng: np.random.Generator
    ) -> np.ndarray:
        if hidden < apc.hidden:
            raise ConfigError(
                f"coupled part: {hidden} hidden units cannot start from the "
                f"{apc.hidden}-unit APC network"
            )
        na, taps = structure.na, structure.n_taps
        lags, lag_taps = min(na, s0.na), min(taps, s0.n_taps)
        # x0 = a x + c per regressor: the APC's normalised lags and SOL taps from the coupled ones.
        a_y, c_y = norm.y_std / n0.y_std, (norm.y_mean - n0.y_mean) / n0.y_std
        a_u, c_u = norm.u_std[1] / n0.u_std[0], (norm.u_mean[1] - n0.u_mean[0]) / n0.u_std[0]
        W1 = rng.normal(0.0, 0.01, (hidden, structure.d))
        b1 = rng.normal(0.0, 0.5, hidden)
        w2 = np.zeros(hidden)
        h = apc.hidden
        W1[:h] = 0.0
        W1[:h, :lags] = apc.W1[:, :lags] * a_y
        sol = na + taps  # the coupled regressor: [lags, PCSV taps, SOL taps]
        W1[:h, sol : sol + lag_taps] = apc.W1[:, s0.na : s0.na + lag_taps] * a_u
        b1[:h] = (
            apc.b1
            + apc.W1[:, :lags].sum(axis=1) * c_y
            + apc.W1[:, s0.na : s0.na + lag_taps].sum(axis=1) * c_u
        )
        w2[:h] = apc.w2 * n0.y_std / norm.y_std
        b2 = (n0.y_std * apc.b2 + n0.y_mean - norm.y_mean) / norm.y_std
        return np.concatenate([W1.reshape(-1), b1, w2, [b2]])

    return init
