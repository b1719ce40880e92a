"""The MPC's step compiled: free runs of a NARX network with forward sensitivities, the
steady-state map's lookups, the real-time iteration (:func:`mpc_solve`) and the whole
step around it (:func:`mpc_step`: low-passes, SOL offset, the model's free run), so a
step is one call instead of some hundred numpy ones.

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
def interp(x, xp, fp):
    """``numpy.interp`` of one ``x`` over a rising ``xp`` (held at the ends)."""
    m = len(xp)
    if x <= xp[0]:
        return fp[0]
    if x >= xp[m - 1]:
        return fp[m - 1]
    i = np.searchsorted(xp, x) - 1
    return fp[i] + (fp[i + 1] - fp[i]) * (x - xp[i]) / (xp[i + 1] - xp[i])


@njit(cache=True)
def map_row(pcsv, grid, table):
    """The steady-state map's SOL row at ``pcsv``: linear between the ``grid`` rows of ``table``."""
    i = min(max(np.searchsorted(grid, pcsv) - 1, 0), len(grid) - 2)
    w = min(max((pcsv - grid[i]) / (grid[i + 1] - grid[i]), 0.0), 1.0)
    return (1.0 - w) * table[i] + w * table[i + 1]


@njit(cache=True)
def _sequence(theta, size, free_s, toeplitz, hist_s, u_mean, u_std):
    """SOL sequence of the blocks ``theta``, and its low-passed values normalised newest first."""
    n = len(free_s)
    u = np.empty(n)
    for j in range(n):
        u[j] = theta[j // size]
    sf = free_s + toeplitz @ u
    hs = np.empty(n + len(hist_s))
    for i in range(n):
        hs[i] = (sf[n - 1 - i] - u_mean) / u_std
    hs[n:] = hist_s
    return u, hs


@njit(cache=True)
def _move_cost(u, sol_now):
    total = (u[0] - sol_now) ** 2
    for j in range(1, len(u)):
        total += (u[j] - u[j - 1]) ** 2
    return total


@njit(cache=True)
def mpc_solve(
    ylags, hp, hist_s, free_s, toeplitz, rf, warm, ff_pcsv, ff_ref, sol_now, move_weight,
    sol_lo, sol_hi, rate, iterations, grid, table, sol_grid,
    W1, b1, w2, b2, lo, hi, na, nb, nk, u_mean_s, u_std_s, y_mean, y_std,
):  # fmt: skip
    """The MPC's SOL blocks for one step (see :class:`rig.control.controllers.MpcController`).

    ``hp``: the normalised PCSV inputs newest first (low-passed plan, then history);
    ``hist_s``: the normalised SOL history; ``free_s``: the low-passed SOL's free
    response plus the offset; ``toeplitz``: the filter's response to the SOL sequence;
    ``rf``: the (delayed) request for y[k+1..k+n+1]; ``warm``: the previous blocks;
    ``ff_pcsv``/``ff_ref``: per block the PCSV duty and request at its end, whose duties on
    the steady-state map (``grid``, ``table``, ``sol_grid``) are the other start point.
    Starts from whichever costs less, takes ``iterations`` damped Gauss-Newton steps on
    the analytic Jacobian (box constraints by clipping), then projects the blocks onto
    the rate constraint along the sequence. Returns ``(blocks, started from ff)``.
    """
    n = len(free_s)
    blocks = len(warm)
    size = n // blocks
    out_scale = y_std / u_std_s
    ff = np.empty(blocks)
    for b in range(blocks):
        row = map_row(ff_pcsv[b], grid, table)
        ff[b] = min(max(interp(ff_ref[b], row, sol_grid), sol_lo), sol_hi)
    best = warm.copy()
    best_cost = np.inf
    from_ff = False
    for start in range(2):
        theta = warm if start == 0 else ff
        u, hs = _sequence(theta, size, free_s, toeplitz, hist_s, u_mean_s, u_std_s)
        out, _ = rollout(ylags, hp, hs, W1, b1, w2, b2, lo, hi, na, nb, nk, n, False)
        cost = move_weight * _move_cost(u, sol_now)
        for j in range(n + 1):
            cost += (out[j] * y_std + y_mean - rf[j]) ** 2
        if cost < best_cost:
            best_cost, from_ff = cost, start == 1
            best = theta.copy()
    theta = best
    # the moves' derivative: move 0 is u[0] - sol_now, move j*size is theta[j] - theta[j-1]
    hess = np.empty((blocks, blocks))
    grad = np.empty(blocks)
    for _ in range(iterations):
        u, hs = _sequence(theta, size, free_s, toeplitz, hist_s, u_mean_s, u_std_s)
        out, jac = rollout(ylags, hp, hs, W1, b1, w2, b2, lo, hi, na, nb, nk, n, True)
        jt = (jac @ toeplitz) * out_scale
        j_theta = np.zeros((n + 1, blocks))
        for m in range(n):
            for r in range(n + 1):
                j_theta[r, m // size] += jt[r, m]
        err = out * y_std + y_mean - rf
        for a in range(blocks):
            grad[a] = 0.0
            for r in range(n + 1):
                grad[a] += j_theta[r, a] * err[r]
            for b in range(blocks):
                acc = 0.0
                for r in range(n + 1):
                    acc += j_theta[r, a] * j_theta[r, b]
                hess[a, b] = acc
        # move penalty: (theta0 - sol_now)^2 + sum (theta_b - theta_{b-1})^2, a tridiagonal Hessian
        grad[0] += move_weight * (theta[0] - sol_now)
        hess[0, 0] += move_weight
        for b in range(1, blocks):
            d = move_weight * (theta[b] - theta[b - 1])
            grad[b] += d
            grad[b - 1] -= d
            hess[b, b] += move_weight
            hess[b - 1, b - 1] += move_weight
            hess[b, b - 1] -= move_weight
            hess[b - 1, b] -= move_weight
        damping = 1e-6 + 1e-3 * np.trace(hess) / blocks
        for b in range(blocks):
            hess[b, b] += damping
        step = np.linalg.solve(hess, -grad)
        theta = np.minimum(np.maximum(theta + step, sol_lo), sol_hi)
    previous = sol_now
    for b in range(blocks):
        value = min(max(theta[b], previous - rate), previous + rate)
        theta[b] = min(max(value, sol_lo), sol_hi)
        previous = theta[b]
    return theta, from_ff


@njit(cache=True)
def _filter_step(x, A, B, C, D, u):
    """One sample of the state-space low-pass: ``x`` advanced in place, the filtered value out."""
    y = D * u
    for i in range(len(x)):
        y += C[i] * x[i]
    x[:] = A @ x + B * u
    return y


@njit(cache=True)
def mpc_step(
    filters, A, B, C, D, free, toeplitz, ylags, uhist, memory, past_ref, theta,
    pcsv, sol, pressure, filtered, reference, plan,
    move_weight, offset_gain, sol_lo, sol_hi, rate, iterations, min_gain, max_offset,
    grid, table, sol_grid,
    W1, b1, w2, b2, lo, hi, na, nb, nk, u_mean_p, u_std_p, u_mean_s, u_std_s, y_mean, y_std,
):  # fmt: skip
    """One MPC step (see :class:`rig.control.controllers.MpcController`), state in place.

    Step k (duties ``pcsv``/``sol`` applied, feedback ``pressure``, already low-passed if
    ``filtered``) goes through the low-passes (``filters``: the states of the PCSV, SOL
    and pressure filters, rows 0-2) into the SOL offset estimate and the model's free run
    (``ylags``/``uhist``: the network's delay lines, normalised; ``memory``: ``[offset,
    model output]``); then :func:`mpc_solve` on the coming ``reference`` (k + 1 ...) and
    PCSV ``plan``, from the previous blocks ``theta``, which it replaces. ``past_ref``:
    the last requests, the delayed reference's head, shifted on. Returns whether the
    solve started from the map's duties.
    """
    n = len(free)
    pf_k = _filter_step(filters[0], A, B, C, D, pcsv)
    sf_k = _filter_step(filters[1], A, B, C, D, sol)
    yf_k = pressure if filtered else _filter_step(filters[2], A, B, C, D, pressure)
    offset, y_model = memory[0], memory[1]
    # the SOL offset: the model's error over the map's local gain (only where it has one)
    row = map_row(pf_k, grid, table)
    s = sf_k + offset
    gain = (interp(s + 1.0, sol_grid, row) - interp(s - 1.0, sol_grid, row)) / 2
    if gain > min_gain:
        offset += offset_gain * (yf_k - y_model) / gain
        offset = min(max(offset, -max_offset), max_offset)
    # step k into the network's delay lines, then its y[k+1]
    for i in range(na - 1, 0, -1):
        ylags[i] = ylags[i - 1]
    ylags[0] = (y_model - y_mean) / y_std
    for i in range(uhist.shape[0] - 1, 0, -1):
        uhist[i, 0] = uhist[i - 1, 0]
        uhist[i, 1] = uhist[i - 1, 1]
    uhist[0, 0] = (pf_k - u_mean_p) / u_std_p
    uhist[0, 1] = (sf_k + offset - u_mean_s) / u_std_s
    hidden, d = W1.shape
    x = np.empty(d)
    x[:na] = ylags
    for j in range(nb + 1):
        x[na + j] = uhist[nk - 1 + j, 0]
        x[na + nb + 1 + j] = uhist[nk - 1 + j, 1]
    yn = b2
    for q in range(hidden):
        a = b1[q]
        for i in range(d):
            a += W1[q, i] * x[i]
        yn += w2[q] * 0.5 * (1.0 + math.tanh(0.5 * a))
    y_model = min(max(yn, lo), hi) * y_std + y_mean
    memory[0], memory[1] = offset, y_model
    # the solve's inputs: the low-passed PCSV plan, the delayed request, SOL's free response
    pf = free @ filters[0] + toeplitz @ plan[:n]
    hist = uhist.shape[0]
    hp = np.empty(n + hist)
    for i in range(n):
        hp[i] = (pf[n - 1 - i] - u_mean_p) / u_std_p
    hp[n:] = uhist[:, 0]
    hist_s = np.ascontiguousarray(uhist[:, 1])
    delay = len(past_ref)
    rf = np.empty(n + 1)
    for j in range(n + 1):
        rf[j] = past_ref[j] if j < delay else reference[j - delay]
    free_s = free @ filters[1] + offset
    blocks = len(theta)
    size = n // blocks
    ff_pcsv = np.empty(blocks)
    ff_ref = np.empty(blocks)
    for b in range(blocks):
        ff_pcsv[b] = plan[min((b + 1) * size, len(plan)) - 1]
        ff_ref[b] = reference[min((b + 1) * size, len(reference) - 1)]
    solution, from_ff = mpc_solve(
        ylags, hp, hist_s, free_s, toeplitz, rf, theta, ff_pcsv, ff_ref, sol, move_weight,
        sol_lo, sol_hi, rate, iterations, grid, table, sol_grid,
        W1, b1, w2, b2, lo, hi, na, nb, nk, u_mean_s, u_std_s, y_mean, y_std,
    )  # fmt: skip
    theta[:] = solution
    if delay:
        past_ref[: delay - 1] = past_ref[1:]
        past_ref[delay - 1] = reference[0]
    return from_ff
