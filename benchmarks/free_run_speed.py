"""Simulation training's inner loop: the compiled free run against the torch one it replaced.

One LM iteration of simulation training evaluates the free run of every window and its
Jacobian (forward sensitivities), then the normal equations ``J^T J``, ``J^T r`` of the
stacked objective. This times both on the robust recipe's APC problem (its structure and
its two training records, the default unit's ``apc-id`` and ``aprbs-apc-id`` at 40 C,
normalised as training does), at the recipe's window horizons and on the held-out tails'
full-length free run that validates every iteration, side by side in one run:

* ``torch``: the recurrence as torch calls per step and the sensitivities by ``baddbmm``
  per step or one triangular solve (the implementation before ``rig.ident.kernel``,
  reproduced here);
* ``kernel``: :class:`rig.ident.lm.SimulationProblem` (``rig.ident.kernel.free_run``).

Then the normal equations of the objective ``[segments' free runs, 0.5 x one-step]``:
stacking the parts' Jacobians and multiplying, against ``rig.ident.lm.normal_equations``.

    .venv/bin/python benchmarks/free_run_speed.py [--repeat 5] [--cache /tmp/ri3]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from rig.ident import lm
from rig.ident.delays import DelayStructure, Normalisation, regressors
from rig.ident.narx import split_theta
from rig.ident.pipeline import _segments, training_records
from rig.ident.recipe import default_config
from rig.ident.train import _init_theta
from rig.vocab import ModelKind

DTYPE = torch.float64


class TorchFreeRun:
    """The free run and its forward sensitivities as torch calls (the replaced implementation)."""

    def __init__(self, problem: lm.SimulationProblem) -> None:
        self.s, self.hidden, self.P = problem.structure, problem.hidden, problem.n_params
        self.xu, self.y0 = torch.as_tensor(problem.xu), torch.as_tensor(problem.y0)
        self.t, self.limits = torch.as_tensor(problem.t), problem.limits

    def residuals(self, theta: torch.Tensor, jac: bool = True):
        na, H, P = self.s.na, self.hidden, self.P
        W1, b1, w2, b2 = split_theta(theta, H, self.s.d)
        W1y, W1u = W1[:, :na], W1[:, na:]
        W1yT = W1y.T.contiguous()
        L, B = self.t.shape
        yb = torch.empty(L + na, B, dtype=DTYPE)
        yb[L:] = self.y0.T
        a_u = torch.addmm(b1, self.xu.reshape(L * B, -1), W1u.T).reshape(L, B, H)
        sg_all = torch.empty(L, B, H, dtype=DTYPE)
        b2v = b2.expand(B)
        clip = self.limits is not None
        lo, hi = self.limits if self.limits is not None else (0.0, 0.0)
        for k in range(L):
            c = L - k
            torch.sigmoid(torch.addmm(a_u[k], yb[c : c + na].T, W1yT), out=sg_all[k])
            torch.addmv(b2v, sg_all[k], w2, out=yb[c - 1])
            if clip:
                yb[c - 1].clamp_(lo, hi)
        out = yb[:L].flip(0)
        r = (out - self.t).reshape(-1)
        if not jac:
            return r, None
        ylags = yb.unfold(0, na, 1)[1 : L + 1].flip(0)
        x = torch.cat([ylags, self.xu], dim=2)
        ds = sg_all * (1.0 - sg_all) * w2
        ones = torch.ones(L, B, 1, dtype=DTYPE)
        direct = torch.cat(
            [(ds[..., :, None] * x[..., None, :]).reshape(L, B, -1), ds, sg_all, ones], dim=2
        )
        coupling = ds @ W1y
        if clip:
            inside = ((out > lo) & (out < hi)).to(DTYPE)[..., None]
            direct, coupling = direct * inside, coupling * inside
        if B * L * P * 1e-9 < 40e-6:  # the old rule: few long windows, one triangular solve
            M = torch.eye(L, dtype=DTYPE).repeat(B, 1, 1)
            for i in range(1, min(na, L - 1) + 1):
                torch.diagonal(M, offset=-i, dim1=1, dim2=2).copy_(-coupling[i:, :, i - 1].T)
            S = torch.linalg.solve_triangular(
                M, direct.transpose(0, 1), upper=False, unitriangular=True
            )
        else:
            sb = torch.zeros(B, L + na, P, dtype=DTYPE)
            for k in range(L):
                c = L - k
                torch.baddbmm(
                    direct[k][:, None, :],
                    coupling[k][:, None, :],
                    sb[:, c : c + na],
                    out=sb[:, c - 1 : c].view(B, 1, P),
                )
            S = sb[:, :L].flip(1)
        return r, S.transpose(0, 1).reshape(-1, P)


def best_of(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5, help="best of this many calls")
    ap.add_argument("--cache", type=Path, help="robust_ident.py's campaign cache")
    args = ap.parse_args()
    from robust_ident import campaign

    torch.set_num_threads(1)  # as training runs
    records = campaign(0, 40.0, 0, args.cache)
    cfg = default_config(ModelKind.APC, seed=0, progress=False)
    segments = _segments(training_records(records, {ModelKind.APC: cfg})[ModelKind.APC], "apc")
    s = DelayStructure(cfg.na, cfg.nb, cfg.nk, 1)
    hidden = cfg.hidden[0]
    u_all = np.concatenate([u for u, _ in segments])
    y_all = np.concatenate([y for _, y in segments])
    norm = Normalisation.fit(u_all, y_all)
    data = [(norm.u(u), norm.y(y)) for u, y in segments]
    limits = (float(norm.y(y_all.min())), float(norm.y(y_all.max())))
    theta = _init_theta(np.random.default_rng(0), hidden, s.d)
    print(
        f"APC problem: {len(data)} segments of {', '.join(str(len(y)) for _, y in data)} steps, "
        f"{s.na}/{s.nb} delays, {hidden} hidden units, {theta.numel()} weights; "
        f"best of {args.repeat}, one thread"
    )
    print(f"{'free run (ms per call)':34s} {'torch':>9s} {'kernel':>9s} {'ratio':>7s}  max |dJ|")
    for horizon in (*cfg.horizons, None):
        held_out = horizon is None
        parts = []
        for z, y in data:
            tail = slice(-len(y) // 5, None) if held_out else slice(None)
            length = len(y[tail])
            parts.append(
                lm.SimulationProblem(z[tail], y[tail], s, hidden, horizon or length, limits=limits)
            )
        for jac in (True, False) if not held_out else (False,):
            old = [TorchFreeRun(p) for p in parts]
            t_old = best_of(lambda o=old, j=jac: [p.residuals(theta, j) for p in o], args.repeat)
            t_new = best_of(lambda n=parts, j=jac: [p.residuals(theta, j) for p in n], args.repeat)
            diff = 0.0
            for p, o in zip(parts, old, strict=True):
                r_new, J_new = p.residuals(theta, jac)
                r_old, J_old = o.residuals(theta, jac)
                diff = max(diff, float((r_new - r_old).abs().max()))
                if jac:
                    diff = max(diff, float((J_new - J_old).abs().max()))
            label = (
                "held-out tails, full length"
                if held_out
                else f"L={horizon} x {sum(p.n_windows for p in parts)} windows"
            ) + (", Jacobian" if jac else "")
            ratio = t_old / t_new
            print(f"{label:34s} {1e3 * t_old:9.1f} {1e3 * t_new:9.1f} {ratio:6.1f}x  {diff:.1e}")

    one = lm.OneStepProblem(
        np.vstack([regressors(z, y, s) for z, y in data]),
        np.concatenate([y[s.n0 :] for _, y in data]),
        hidden,
    )
    sims = lm.Segments(
        [lm.SimulationProblem(z, y, s, hidden, cfg.horizons[0], limits=limits) for z, y in data]
    )
    objective = lm.Stacked([(sims, 1.0), (one, cfg.one_step_weight)])

    def stacked():
        r, J = objective.residuals(theta)
        return r, J.T @ J, J.T @ r

    t_old = best_of(stacked, args.repeat)
    t_new = best_of(lambda: lm.normal_equations(objective, theta), args.repeat)
    (_, A_old, g_old), (_, A_new, g_new) = stacked(), lm.normal_equations(objective, theta)
    diff = max(float((A_old - A_new).abs().max()), float((g_old - g_new).abs().max()))
    print(
        f"{'normal equations, L=' + str(cfg.horizons[0]) + ' + one-step':34s} "
        f"{1e3 * t_old:9.1f} {1e3 * t_new:9.1f} {t_old / t_new:6.1f}x  {diff:.1e}"
        "   (stacked J, then J^T J | summed per part)"
    )


if __name__ == "__main__":
    main()
