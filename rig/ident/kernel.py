"""The compiled free run of a NARX network over a batch of windows, with its exact Jacobian.

:class:`rig.ident.lm.SimulationProblem` spends nearly all of simulation training here: one
step of the recurrence is a few hundred flops per window, far below what a torch call costs,
so the recurrence and its forward sensitivities run as one numba loop per window, writing the
residuals and the Jacobian rows straight into their final layout (row ``k * B + b`` for step
``k`` of window ``b``).

Every numba function lives in this one module on purpose: numba's on-disk cache
(``cache=True``) only notices edits to the file that defines a cached function.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy")
def free_run(
    theta: np.ndarray,
    hidden: int,
    na: int,
    xu: np.ndarray,
    y0: np.ndarray,
    target: np.ndarray,
    lo: float,
    hi: float,
    clip: bool,
    jac: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """Free-run residuals ``r`` (L * B) and, with ``jac``, their Jacobian ``J`` (L * B, P).

    ``theta`` is ``[W1 (hidden x d, row-major), b1, w2, b2]`` on the regressor ``[y[k-1] ..
    y[k-na], input taps]``; ``xu`` (L, B, d - na) the input taps of each window's steps,
    ``y0`` (B, na) each window's measured output lags (newest first), ``target`` (L, B).
    With ``clip`` the simulated output is held in ``[lo, hi]``, and a held output moves
    neither with the weights nor with its past (its Jacobian row and coupling are zero).
    Without ``jac``, ``J`` is an empty (0, P) array.
    """
    L, B, m = xu.shape
    d = na + m
    P = hidden * d + 2 * hidden + 1
    W1 = theta[: hidden * d].reshape(hidden, d)
    b1 = theta[hidden * d : hidden * d + hidden]
    w2 = theta[hidden * d + hidden : hidden * d + 2 * hidden]
    b2 = theta[hidden * d + 2 * hidden]
    r = np.empty(L * B)
    J = np.zeros((L * B if jac else 0, P))
    x = np.empty(d)
    s = np.empty(hidden)
    ds = np.empty(hidden)
    coupling = np.empty(na)
    # Simulated outputs in reversed time per window: ybuf[L + i] is lag i + 1 at the start,
    # ybuf[L - 1 - k] is y[k], so the lags of step k are the contiguous ybuf[L - k .. + na].
    ybuf = np.empty(L + na)
    for b in range(B):
        for i in range(na):
            ybuf[L + i] = y0[b, i]
        for k in range(L):
            c = L - k
            for i in range(na):
                x[i] = ybuf[c + i]
            for j in range(m):
                x[na + j] = xu[k, b, j]
            out = b2
            for h in range(hidden):
                a = b1[h]
                for j in range(d):
                    a += W1[h, j] * x[j]
                s[h] = 1.0 / (1.0 + math.exp(-a))
                out += w2[h] * s[h]
            inside = True
            if clip:
                if out <= lo:
                    out, inside = lo, False
                elif out >= hi:
                    out, inside = hi, False
            ybuf[c - 1] = out
            row = k * B + b
            r[row] = out - target[k, b]
            if not jac or not inside:
                continue
            for h in range(hidden):
                ds[h] = s[h] * (1.0 - s[h]) * w2[h]
                for j in range(d):
                    J[row, h * d + j] = ds[h] * x[j]
                J[row, hidden * d + h] = ds[h]
                J[row, hidden * d + hidden + h] = s[h]
            J[row, P - 1] = 1.0
            # Forward sensitivities: S[k] = direct[k] + sum_i (d y[k] / d y[k-1-i]) S[k-1-i];
            # the measured lags before the window do not move with the weights.
            for i in range(na):
                acc = 0.0
                for h in range(hidden):
                    acc += ds[h] * W1[h, i]
                coupling[i] = acc
            for i in range(min(na, k)):
                ci = coupling[i]
                if ci == 0.0:
                    continue
                prev = (k - 1 - i) * B + b
                for p in range(P):
                    J[row, p] += ci * J[prev, p]
    return r, J
