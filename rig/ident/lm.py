"""Levenberg-Marquardt in torch (float64) and the NARX residuals with analytic Jacobians.

Two problems are provided:

* :class:`OneStepProblem`: series-parallel (one-step-ahead) residuals, as the paper trained.
* :class:`SimulationProblem`: parallel (free-run) residuals on windows of the record, each
  started from measured outputs; the Jacobian is propagated through the recurrence by
  forward sensitivities, exactly (no truncation), in a compiled loop (:mod:`rig.ident.kernel`).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import torch
from scipy.linalg import blas
from tqdm.auto import tqdm

from rig.ident.delays import DelayStructure, input_taps, output_lags
from rig.ident.kernel import free_run
from rig.ident.narx import split_theta

DTYPE = torch.float64


#: What LM needs of a problem per iteration: residuals ``r``, ``J^T J`` and ``J^T r``.
Gram = tuple[torch.Tensor, torch.Tensor, torch.Tensor]


class Problem(Protocol):
    n_params: int

    def residuals(
        self, theta: torch.Tensor, jac: bool = True
    ) -> tuple[torch.Tensor, torch.Tensor | None]: ...


def _forward(theta: torch.Tensor, hidden: int, x: torch.Tensor):
    W1, b1, w2, b2 = split_theta(theta, hidden, x.shape[-1])
    s = torch.sigmoid(x @ W1.T + b1)
    return s, s @ w2 + b2, W1, w2


def _direct_jacobian(
    x: torch.Tensor, s: torch.Tensor, w2: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """d yhat / d theta holding the regressor fixed, and ``ds = w2 * sigmoid'``."""
    ds = s * (1.0 - s) * w2
    dW1 = (ds[:, :, None] * x[:, None, :]).reshape(x.shape[0], -1)
    ones = torch.ones(x.shape[0], 1, dtype=x.dtype)
    return torch.cat([dW1, ds, s, ones], dim=1), ds


class OneStepProblem:
    """One-step-ahead residuals ``yhat[k] - y[k]`` on normalised regressors."""

    def __init__(self, x: np.ndarray, target: np.ndarray, hidden: int) -> None:
        self.x = torch.as_tensor(x, dtype=DTYPE)
        self.t = torch.as_tensor(target, dtype=DTYPE)
        self.hidden = hidden
        self.n_params = hidden * self.x.shape[1] + 2 * hidden + 1

    def residuals(self, theta: torch.Tensor, jac: bool = True):
        s, yhat, _, w2 = _forward(theta, self.hidden, self.x)
        r = yhat - self.t
        if not jac:
            return r, None
        J, _ = _direct_jacobian(self.x, s, w2)
        return r, J


def windows(n: int, n0: int, horizon: int, stride: int | None = None) -> np.ndarray:
    """Start indices of simulation windows of ``horizon`` samples covering ``n0 .. n``."""
    horizon = min(horizon, n - n0)
    stride = stride or max(1, horizon // 2)
    starts = list(range(n0, n - horizon + 1, stride))
    if starts[-1] != n - horizon:
        starts.append(n - horizon)
    return np.asarray(starts)


class SimulationProblem:
    """Free-run residuals on windows; each window starts from measured outputs.

    ``limits`` (normalised) clip the simulated output inside the recurrence, so a
    model can reproduce hard saturations (an overflowing tank, a pressure at its
    supply limit).
    """

    def __init__(
        self,
        z: np.ndarray,
        y_n: np.ndarray,
        structure: DelayStructure,
        hidden: int,
        horizon: int,
        stride: int | None = None,
        limits: tuple[float, float] | None = None,
    ) -> None:
        s = structure
        self.structure, self.hidden = s, hidden
        xu = input_taps(z, s)  # row i is for sample k = n0 + i
        yl = output_lags(y_n, s)
        starts = windows(len(y_n), s.n0, horizon, stride)
        self.horizon = h = min(horizon, len(y_n) - s.n0)
        idx = (starts - s.n0)[:, None] + np.arange(h)[None, :]
        self.xu = np.ascontiguousarray(xu[idx].transpose(1, 0, 2), dtype=float)  # (L, B, nu*taps)
        self.y0 = np.ascontiguousarray(yl[starts - s.n0], dtype=float)  # (B, na), newest first
        self.t = np.ascontiguousarray(
            y_n[starts[:, None] + np.arange(h)[None, :]].T, dtype=float
        )  # (L, B)
        self.limits = limits
        self.n_params = hidden * s.d + 2 * hidden + 1

    @property
    def n_windows(self) -> int:
        return self.y0.shape[0]

    def residuals(self, theta: torch.Tensor, jac: bool = True):
        lo, hi = self.limits if self.limits is not None else (0.0, 0.0)
        r, J = free_run(
            np.ascontiguousarray(theta.detach().numpy(), dtype=float),
            self.hidden,
            self.structure.na,
            self.xu,
            self.y0,
            self.t,
            float(lo),
            float(hi),
            self.limits is not None,
            jac,
        )
        return torch.from_numpy(r), (torch.from_numpy(J) if jac else None)


class Stacked:
    """Several problems on the same weights, each weighted by ``weight`` times its mean square."""

    #: Its residuals are already mean-normalised: their sum of squares is the weighted mean square,
    #: as if there were one sample (weight decay on top must not scale with the residual count).
    samples = 1

    def __init__(self, parts: list[tuple[Problem, float]]) -> None:
        self.parts = parts
        self.n_params = parts[0][0].n_params

    def residuals(self, theta: torch.Tensor, jac: bool = True):
        rs, js = [], []
        for problem, weight in self.parts:
            r, J = problem.residuals(theta, jac)
            scale = math.sqrt(weight / r.numel())
            rs.append(scale * r)
            if J is not None:
                js.append(scale * J)
        return torch.cat(rs), (torch.cat(js) if jac else None)

    def gram(self, theta: torch.Tensor) -> Gram:
        rs, A, g = [], None, None
        for problem, weight in self.parts:
            r, Ap, gp = normal_equations(problem, theta)
            scale = math.sqrt(weight / r.numel())
            rs.append(scale * r)
            A = scale**2 * Ap if A is None else A.add_(Ap, alpha=scale**2)
            g = scale**2 * gp if g is None else g.add_(gp, alpha=scale**2)
        assert A is not None and g is not None, "a stack has at least one part"
        return torch.cat(rs), A, g


class Segments:
    """Several problems on the same weights, their residuals side by side (unweighted).

    One problem per record segment: regressors and free-run windows never cross from one
    segment into the next.
    """

    def __init__(self, parts: list[Problem]) -> None:
        self.parts = parts
        self.n_params = parts[0].n_params

    def residuals(self, theta: torch.Tensor, jac: bool = True):
        out = [problem.residuals(theta, jac) for problem in self.parts]
        rs = torch.cat([r for r, _ in out])
        if not jac:
            return rs, None
        return rs, torch.cat([J for _, J in out if J is not None])

    def gram(self, theta: torch.Tensor) -> Gram:
        out = [normal_equations(problem, theta) for problem in self.parts]
        return (
            torch.cat([r for r, _, _ in out]),
            torch.stack([A for _, A, _ in out]).sum(0),
            torch.stack([g for _, _, g in out]).sum(0),
        )


class Regularised:
    """Adds weight decay ``l2 * |theta|^2`` (relative to the mean squared residual) to a problem."""

    def __init__(self, problem: Problem, l2: float) -> None:
        self.problem, self.l2 = problem, l2
        self.n_params = problem.n_params

    def residuals(self, theta: torch.Tensor, jac: bool = True):
        r, J = self.problem.residuals(theta, jac)
        scale = math.sqrt(self.l2 * getattr(self.problem, "samples", r.numel()))
        r = torch.cat([r, scale * theta])
        if J is not None:
            J = torch.cat([J, scale * torch.eye(theta.numel(), dtype=DTYPE)])
        return r, J

    def gram(self, theta: torch.Tensor) -> Gram:
        r, A, g = normal_equations(self.problem, theta)
        weight = self.l2 * getattr(self.problem, "samples", r.numel())
        A = A + weight * torch.eye(theta.numel(), dtype=DTYPE)
        return torch.cat([r, math.sqrt(weight) * theta]), A, g + weight * theta


@dataclass
class LMResult:
    theta: torch.Tensor
    cost: float  # 0.5 * mean squared residual at theta
    val: float  # validation criterion at theta (nan without validation)
    n_iter: int
    reason: str
    history: list[tuple[float, float]] = field(default_factory=list)


def normal_equations(problem: Problem, theta: torch.Tensor) -> Gram:
    """``(r, J^T J, J^T r)`` of ``problem`` at ``theta``.

    The composite problems (:class:`Stacked`, :class:`Segments`, :class:`Regularised`) sum
    their parts' products instead of stacking the parts' Jacobians into one (several times
    the size of a part's, copied per LM iteration).
    """
    if isinstance(problem, Stacked | Segments | Regularised):
        return problem.gram(theta)
    r, J = problem.residuals(theta)
    assert J is not None, "a problem asked for its Jacobian returns one"
    return r, gram_matrix(J), J.T @ r


def gram_matrix(J: torch.Tensor) -> torch.Tensor:
    """``J^T J`` by BLAS ``dsyrk``: one triangle (half the products of ``J.T @ J``; it was
    most of the training time), mirrored. A row-major ``J`` is its transpose in column-major
    order, so BLAS reads it in place."""
    upper = blas.dsyrk(1.0, J.numpy().T, trans=0)
    return torch.from_numpy(upper + np.triu(upper, 1).T)


def levenberg_marquardt(
    problem: Problem,
    theta0: torch.Tensor,
    *,
    max_iter: int = 200,
    tol_grad: float = 1e-9,
    tol_step: float = 1e-9,
    tol_cost: float = 1e-12,
    tau: float = 1e-3,
    validate: Callable[[torch.Tensor], float] | None = None,
    patience: int = 10,
    progress: bool = False,
    desc: str = "LM",
) -> LMResult:
    """Minimise ``0.5 * mean(r^2)`` with Nielsen's damping update.

    Stops on the gradient infinity-norm, the relative step, a stalled cost, or
    ``patience`` accepted steps without a better validation value (the best
    validated parameters are returned).
    """
    theta = theta0.clone().to(DTYPE)
    r, A, g = normal_equations(problem, theta)
    m = r.numel()
    cost = 0.5 * float(r @ r) / m
    A, g = A / m, g / m
    mu = tau * float(A.diagonal().max())
    nu = 2.0
    best_theta, best_val = theta.clone(), (validate(theta) if validate else math.nan)
    since_best, history, reason = 0, [(cost, best_val)], "max_iter"
    eye = torch.eye(theta.numel(), dtype=DTYPE)
    # Bars only on a terminal: redirected into a file they are hundreds of lines of noise.
    shown = progress and sys.stderr.isatty()
    bar = tqdm(total=max_iter, desc=desc, disable=not shown, leave=False, dynamic_ncols=True)
    it = 0
    try:
        for _ in range(max_iter):
            it += 1
            bar.update(1)
            if float(g.abs().max()) <= tol_grad:
                reason = "gradient"
                break
            try:
                chol = torch.linalg.cholesky(A + mu * eye)
                step = -torch.cholesky_solve(g[:, None], chol).squeeze(1)
            except RuntimeError:
                mu *= nu
                nu *= 2.0
                continue
            if float(step.norm()) <= tol_step * (float(theta.norm()) + tol_step):
                reason = "step"
                break
            trial = theta + step
            r_new, _ = problem.residuals(trial, jac=False)
            cost_new = 0.5 * float(r_new @ r_new) / m
            predicted = 0.5 * float(step @ (mu * step - g))
            rho = (cost - cost_new) / predicted if predicted > 0 else -1.0
            if not math.isfinite(cost_new) or rho <= 0:
                mu *= nu
                nu *= 2.0
                if mu > 1e16:
                    reason = "damping"
                    break
                continue
            improvement = cost - cost_new
            theta = trial
            r, A, g = normal_equations(problem, theta)
            cost = 0.5 * float(r @ r) / m
            A, g = A / m, g / m
            mu *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            nu = 2.0
            val = validate(theta) if validate else math.nan
            history.append((cost, val))
            if validate:
                bar.set_postfix(cost=f"{cost:.3g}", val=f"{val:.3g}", mu=f"{mu:.1e}")
            else:
                bar.set_postfix(cost=f"{cost:.3g}", mu=f"{mu:.1e}")
            if validate:
                if val < best_val:
                    best_theta, best_val, since_best = theta.clone(), val, 0
                else:
                    since_best += 1
                    if since_best >= patience:
                        reason = "validation"
                        break
            else:
                best_theta = theta
            if improvement <= tol_cost * max(cost, 1e-30):
                reason = "cost"
                break
    finally:
        bar.close()
    final = best_theta if validate else theta
    r, _ = problem.residuals(final, jac=False)
    return LMResult(final, 0.5 * float(r @ r) / m, best_val, it, reason, history)
