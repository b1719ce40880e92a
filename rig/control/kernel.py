"""The MPC's inner loop compiled: free runs of a NARX network with forward sensitivities.

All numba functions of :mod:`rig.control` live in this one module (numba's on-disk cache
only notices edits to the file that defines a cached function). Everything is in the
network's normalised units; :class:`rig.control.model.ControlModel` scales.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def rollout(ylags0, hp, hs, W1, b1, w2, b2, lo, hi, na, nb, nk, n, want_jac):
    """Free run of y[k+1..k+n+1] from output lags ``ylags0`` (newest first).

    ``hp``/``hs``: PCSV/SOL inputs newest first, the ``n`` future ones (u[k+n] .. u[k+1])
    then the history (u[k], u[k-1], ...). Returns the outputs and, with ``want_jac``,
    d y[k+1+j] / d u_sol[k+1+m] as an (n + 1, n) array (else a 1 x 1 dummy). An output
    clipped to ``lo``/``hi`` has a zero derivative.
    """
    hidden, d = W1.shape
    ylags = ylags0.copy()
    out = np.empty(n + 1)
    jac = np.zeros((n + 1, n)) if want_jac else np.zeros((1, 1))
    slags = np.zeros((na, n))
    x = np.empty(d)
    act = np.empty(hidden)
    g = np.empty(d)
    dy = np.empty(n)
    sol0 = na + nb + 1
    for j in range(n + 1):
        start = n - j + nk - 1
        for i in range(na):
            x[i] = ylags[i]
        for i in range(nb + 1):
            x[na + i] = hp[start + i]
            x[sol0 + i] = hs[start + i]
        yn = b2
        for q in range(hidden):
            a = b1[q]
            for i in range(d):
                a += W1[q, i] * x[i]
            s = 0.5 * (1.0 + math.tanh(0.5 * a))
            act[q] = s
            yn += w2[q] * s
        clipped = yn < lo or yn > hi
        yn = min(max(yn, lo), hi)
        out[j] = yn
        if want_jac:
            for m in range(n):
                dy[m] = 0.0
            if not clipped:
                for i in range(d):
                    g[i] = 0.0
                for q in range(hidden):
                    c = w2[q] * act[q] * (1.0 - act[q])
                    for i in range(d):
                        g[i] += c * W1[q, i]
                for m in range(n):
                    acc = 0.0
                    for i in range(na):
                        acc += g[i] * slags[i, m]
                    dy[m] = acc
                # SOL tap i holds future input m = j - nk - i
                for i in range(nb + 1):
                    m = j - nk - i
                    if 0 <= m < n:
                        dy[m] += g[sol0 + i]
            for m in range(n):
                jac[j, m] = dy[m]
            for i in range(na - 1, 0, -1):
                for m in range(n):
                    slags[i, m] = slags[i - 1, m]
            for m in range(n):
                slags[0, m] = dy[m]
        for i in range(na - 1, 0, -1):
            ylags[i] = ylags[i - 1]
        ylags[0] = yn
    return out, jac


@njit(cache=True)
def rollout_rows(ylags0, hp, hs_rows, W1, b1, w2, b2, lo, hi, na, nb, nk, n):
    """:func:`rollout` without derivatives for every row of ``hs_rows``: (rows, n + 1)."""
    rows = hs_rows.shape[0]
    out = np.empty((rows, n + 1))
    for r in range(rows):
        y, _ = rollout(ylags0, hp, hs_rows[r], W1, b1, w2, b2, lo, hi, na, nb, nk, n, False)
        out[r] = y
    return out
