"""Time to the same loss on one NARX training problem: our LM, SciPy's MINPACK LM, torch Adam.

The problem is the paper's APC structure (8 input / 9 output delays, one sigmoid
hidden layer) trained one-step-ahead on 120 s of 10 ms data from a saturating,
second-order, hydraulic-like test system. All three start from the same seeded
weights. Our LM runs first with the settings training uses; its final loss, plus
0.1 %, is the target the others must reach. Each method's loss is recorded at every
function evaluation, so "time to target" includes all of its overhead.

    .venv/bin/python benchmarks/identify_speed.py [--hidden 8] [--budget 60]
"""

from __future__ import annotations

import argparse
import contextlib
import time

import numpy as np
import torch
from scipy.optimize import least_squares

from rig.ident.delays import DelayStructure, Normalisation, regressors
from rig.ident.lm import DTYPE, OneStepProblem, levenberg_marquardt
from rig.ident.train import TrainConfig, _init_theta
from rig.vocab import STEP_S


def test_system(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """SOL-like duty (%) -> pressure (bar): a static dead-zone/saturation map, 2nd order."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * STEP_S
    freqs = rng.uniform(0.05, 10.0, 50)
    u = sum(
        rng.uniform(0.2, 1.0) * np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi)) for f in freqs
    )
    u = 60 + 40 * u / np.abs(u).max()
    g = np.clip((u - 50.0) / 40.0, -0.2, 1.0) * 8.0
    y = np.zeros(n)
    for k in range(2, n):
        y[k] = 1.6 * y[k - 1] - 0.65 * y[k - 2] + 0.05 * g[k - 1] - 0.002 * y[k - 1] ** 2
    return u, y + rng.normal(0, 0.02, n)


class Recorder:
    """Wall time and loss at every evaluation; remembers when the target was first met."""

    def __init__(self, target: float | None = None) -> None:
        self.t0 = time.perf_counter()
        self.target = target
        self.hit: float | None = None
        self.best = np.inf
        self.evals = 0
        self.trace: list[tuple[float, float]] = []

    def __call__(self, loss: float) -> None:
        self.evals += 1
        self.trace.append((time.perf_counter() - self.t0, loss))
        self.best = min(self.best, loss)
        if self.hit is None and self.target is not None and loss <= self.target:
            self.hit = time.perf_counter() - self.t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hidden", type=int, default=8)
    ap.add_argument(
        "--budget", type=float, default=60.0, help="seconds each of SciPy and Adam may run"
    )
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)

    u, y = test_system(12_000)
    s = DelayStructure(na=9, nb=8, nk=1, n_u=1)
    norm = Normalisation.fit(u[:, None], y)
    yn = norm.y(y)
    x, target_y = regressors(norm.u(u[:, None]), yn, s), yn[s.n0 :]
    problem = OneStepProblem(x, target_y, args.hidden)
    theta0 = _init_theta(np.random.default_rng(args.seed), args.hidden, s.d)
    m = len(target_y)
    print(
        f"problem: {m} one-step residuals, {problem.n_params} weights "
        f"(H={args.hidden}, na=9, nb=8), torch threads 1"
    )

    # Our LM with the settings training uses; its final loss (+0.1 %) is the target.
    rec_lm = Recorder()

    class Recorded:
        n_params = problem.n_params

        def residuals(self, theta, jac=True):
            r, J = problem.residuals(theta, jac)
            rec_lm(float(r @ r) / m)
            return r, J

    t0 = time.perf_counter()
    res = levenberg_marquardt(Recorded(), theta0, max_iter=TrainConfig().max_iter)
    t_lm = time.perf_counter() - t0
    loss_lm = 2 * res.cost  # mean squared residual
    target = 1.001 * loss_lm
    rec_lm.hit = next(t for t, loss in rec_lm.trace if loss <= target)

    # SciPy MINPACK LM with the same analytic Jacobian (numpy in, numpy out).
    rec_sp = Recorder(target)
    sp_deadline = time.perf_counter() + args.budget

    def fun(th):
        r, _ = problem.residuals(torch.as_tensor(th, dtype=DTYPE), jac=False)
        r = r.numpy()
        rec_sp(float(r @ r) / m)
        if rec_sp.hit is not None or time.perf_counter() > sp_deadline:
            raise StopIteration
        return r

    def jac(th):
        return problem.residuals(torch.as_tensor(th, dtype=DTYPE))[1].numpy()

    with contextlib.suppress(StopIteration):
        least_squares(
            fun,
            theta0.numpy(),
            jac=jac,
            method="lm",
            xtol=1e-12,
            ftol=1e-12,
            gtol=1e-12,
            max_nfev=100_000,
        )

    # Adam on the mean squared one-step error, full batch.
    rec_ad = Recorder(target)
    theta = theta0.clone().requires_grad_(True)
    opt = torch.optim.Adam([theta], lr=1e-2)
    deadline = time.perf_counter() + args.budget
    while time.perf_counter() < deadline and rec_ad.hit is None:
        opt.zero_grad()
        r, _ = problem.residuals(theta, jac=False)
        loss = (r @ r) / m
        loss.backward()
        opt.step()
        rec_ad(float(loss.detach()))

    def show(name: str, rec: Recorder) -> str:
        hit = f"{rec.hit:8.2f} s" if rec.hit is not None else f"not in {args.budget:.0f} s"
        return f"| {name} | {hit} | {rec.evals} | {rec.best:.4g} |"

    print(
        f"target loss (normalised MSE): {target:.4g}  (our LM's final {loss_lm:.4g} + 0.1 %, "
        f"{res.n_iter} iterations, {t_lm:.2f} s, stop: {res.reason})"
    )
    print("| method | time to target | evaluations | best loss |")
    print("|---|---|---|---|")
    print(show("rig LM (torch, analytic Jacobian)", rec_lm))
    print(show("scipy least_squares(method='lm'), same Jacobian", rec_sp))
    print(show("torch Adam (lr 1e-2, full batch)", rec_ad))


if __name__ == "__main__":
    main()
