"""Neural state-space models (SUBNET style): an encoder for the initial state, a state network.

After Beintema, Toth and Schoukens (2021), "Nonlinear state-space identification using deep
encoder networks" (deepSI's ``SS_encoder``), in normalised units and small enough for the
project's Levenberg-Marquardt engine:

* encoder: the state ``x[k]`` from the delay-line regressor ``phi[k]`` a NARX of the same
  delays uses (:mod:`rig.ident.delays`: ``y[k-1] .. y[k-na]``, the input taps),
  ``x[k] = E phi + V2 tanh(V1 phi + c1) + c2`` (one tanh layer and a linear skip);
* state network ``x[k+1] = A x + B u + W2 tanh(W1x x + W1u u + b1) + b2`` with
  ``u = u[k + 1 - nk]`` (the dead time of the delay structure);
* output ``y[k] = C . x[k] + y0``, clipped to the output limits.

Training minimises the free-run error over windows of the training record (each window
starts at the encoder on the measured lags before it, and runs ``horizon`` steps on the
state recursion), horizons growing like the NARX recipe's, by :func:`rig.ident.lm.
levenberg_marquardt` with the exact Jacobian of the windows, float64: forward sensitivities
propagated through the recurrence by hand (``torch.func.jacfwd`` over the window batch gives
the same Jacobian 9-18 times slower, measured; docs/benchmarks.md). :func:`train_ss_segments`
is :func:`rig.ident.train.train_narx_segments` for this class: the same segments, hold-outs,
restarts, settle checks and selection.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import asdict
from typing import TYPE_CHECKING, Any

import numpy as np

from rig.errors import ConfigError
from rig.ident.delays import (
    DIVERGENCE_BOUND,
    DelayModel,
    DelayPredictor,
    DelayStructure,
    Normalisation,
    data_hash,
    regressors,
)
from rig.vocab import STEP_S

if TYPE_CHECKING:  # training loads torch; loading and running a model needs numpy only
    import torch

    from rig.ident.lm import Problem
    from rig.ident.train import TrainConfig

log = logging.getLogger(__name__)

#: The model file's ``kind`` of this class.
KIND = "ss"
#: States are held within this many units (normalised) of 0: a diverging state recursion then
#: gives huge but finite outputs (clipped at the output limits), never overflow.
STATE_BOUND = DIVERGENCE_BOUND
#: A free-run output fed back (``push(..., y_sim_k)``) that differs from the model's own last
#: output by more than this (normalised) re-encodes the state.
OVERRIDE_TOLERANCE = 1e-9


def layout(structure: DelayStructure, nx: int, enc_hidden: int, hidden: int) -> list:
    """``(name, shape)`` of every weight array, in the order of the flat parameter vector."""
    d, nu = structure.d, structure.n_u
    return [
        ("E", (nx, d)),
        ("V1", (enc_hidden, d)),
        ("c1", (enc_hidden,)),
        ("V2", (nx, enc_hidden)),
        ("c2", (nx,)),
        ("A", (nx, nx)),
        ("B", (nx, nu)),
        ("W1x", (hidden, nx)),
        ("W1u", (hidden, nu)),
        ("b1", (hidden,)),
        ("W2", (nx, hidden)),
        ("b2", (nx,)),
        ("C", (nx,)),
        ("y0", (1,)),
    ]


#: The weight arrays' names, in :func:`layout` order.
ARRAYS = tuple(name for name, _ in layout(DelayStructure(1, 0), 1, 1, 1))


def n_params(structure: DelayStructure, nx: int, enc_hidden: int, hidden: int) -> int:
    return sum(math.prod(shape) for _, shape in layout(structure, nx, enc_hidden, hidden))


def split(theta, structure: DelayStructure, nx: int, enc_hidden: int, hidden: int) -> dict:
    """Views of a flat parameter vector (numpy or torch) by array name."""
    out, i = {}, 0
    for name, shape in layout(structure, nx, enc_hidden, hidden):
        n = math.prod(shape)
        out[name] = theta[i : i + n].reshape(shape)
        i += n
    return out


class StateSpaceModel(DelayModel):
    """A neural state-space model on the delay structure's inputs (see the module docstring).

    :meth:`predict` is one step ahead in this sense: the encoder on the measured lags before
    sample k gives ``x[k]``, the output map ``y[k]`` (the state network is not used; a model
    trained on simulation error trains its encoder to give the state its windows start from).
    :meth:`simulate` starts at the encoder at ``n0`` on ``y_init`` and runs the state recursion.
    Output limits clip every output, one step and free run; the state recursion does not read
    the output, so a limited output enters it only where the state is re-encoded from outputs
    fed back (:class:`StatePredictor`).
    """

    kind = KIND

    def __init__(
        self,
        structure: DelayStructure,
        norm: Normalisation,
        dt: float,
        weights: dict[str, np.ndarray],
        output_limits: tuple[float, float] | None = None,
        meta: dict | None = None,
    ) -> None:
        super().__init__(structure, norm, dt, output_limits, meta)
        missing = set(ARRAYS) - set(weights)
        if missing:
            raise ConfigError(f"state-space model lacks weights {', '.join(sorted(missing))}")
        w = {k: np.ascontiguousarray(weights[k], dtype=float) for k in ARRAYS}
        nx, he, hf = w["A"].shape[0], w["V1"].shape[0], w["W1x"].shape[0]
        for name, shape in layout(structure, nx, he, hf):
            if w[name].shape != shape:
                raise ConfigError(
                    f"state-space weights do not match: {name} has shape {w[name].shape}, "
                    f"{nx} states, {he} encoder and {hf} state units on regressor length "
                    f"{structure.d} need {shape}"
                )
        self.weights = w
        self.nx, self.enc_hidden, self.hidden = nx, he, hf
        # x[k+1] = [A; W1x] x in one product; the input part is added per step.
        self._AW = np.vstack([w["A"], w["W1x"]])

    @property
    def theta(self) -> np.ndarray:
        """All weights as one vector in :func:`layout` order."""
        return np.concatenate([self.weights[k].reshape(-1) for k in ARRAYS])

    @classmethod
    def from_theta(
        cls,
        theta: np.ndarray,
        structure: DelayStructure,
        norm: Normalisation,
        dt: float,
        dims: tuple[int, int, int],
        output_limits=None,
        meta=None,
    ) -> StateSpaceModel:
        parts = split(np.asarray(theta, dtype=float), structure, *dims)
        return cls(structure, norm, dt, parts, output_limits, meta)

    @property
    def n_params(self) -> int:
        return n_params(self.structure, self.nx, self.enc_hidden, self.hidden)

    # -- normalised maps ------------------------------------------------------------------

    def encode(self, phi: np.ndarray) -> np.ndarray:
        """States ``x`` for regressor rows ``phi`` (M, d) or one regressor (d,)."""
        w = self.weights
        x = phi @ w["E"].T + np.tanh(phi @ w["V1"].T + w["c1"]) @ w["V2"].T + w["c2"]
        return np.clip(x, -STATE_BOUND, STATE_BOUND)

    def output(self, x: np.ndarray) -> np.ndarray:
        """Normalised (unclipped) output of states ``x``."""
        return x @ self.weights["C"] + self.weights["y0"][0]

    def step(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        """The next state from state ``x`` (nx,) and the normalised input ``z`` (n_u,)."""
        w, nx = self.weights, self.nx
        a = self._AW @ x
        a[nx:] += w["W1u"] @ z + w["b1"]
        nxt = a[:nx] + w["B"] @ z + w["W2"] @ np.tanh(a[nx:]) + w["b2"]
        return np.clip(nxt, -STATE_BOUND, STATE_BOUND)

    def f_rows(self, x: np.ndarray) -> np.ndarray:
        """One-step map on regressor rows: the output of the encoded state."""
        return self.output(self.encode(x))

    def f_one(self, x: np.ndarray) -> float:
        return float(self.output(self.encode(x)))

    def predictor(self) -> StatePredictor:
        """Single-step inference with its own delay lines and state (:class:`StatePredictor`)."""
        return StatePredictor(self)


class StatePredictor(DelayPredictor):
    """:class:`~rig.ident.delays.DelayPredictor`'s contract for a state-space model.

    ``predict_next`` is the encoder on the measured delay line (one step ahead, as
    :meth:`StateSpaceModel.predict`). ``simulate_next`` is the output of the free-run state:
    encoded from the free-run delay line when the predictor becomes ready, then advanced by
    the state network on every :meth:`push`. When ``push`` is given a ``y_sim_k`` other than
    the model's own last free-run output (the combined model's min-rule feeding back the other
    branch), or when no free-run output was asked for at the last step, the state is
    re-encoded from the free-run delay line, which then holds the value fed back: the state is
    the one that explains the outputs fed back, as the delay line of a NARX is.
    """

    def __init__(self, model: StateSpaceModel) -> None:
        super().__init__(model.f_one, model.structure, model.norm, None, model.output_limits)
        self._model = model
        self._state: np.ndarray | None = None

    def reset(self) -> None:
        super().reset()
        self._state = None

    def push(self, u_k, y_k: float, y_sim_k: float | None = None) -> None:
        own = self._pending
        super().push(u_k, y_k, y_sim_k)
        if not self.ready:
            self._state = None
            return
        overridden = y_sim_k is not None and (
            own is None or abs((y_sim_k - self._y_mean) / self._y_std - own) > OVERRIDE_TOLERANCE
        )
        if self._state is None or own is None or overridden:
            self._state = self._model.encode(self._x_sim)
        else:
            # The input of the step to k + 1: u[k + 1 - nk], the first tap of the delay line.
            self._state = self._model.step(self._state, self._uhist[self.structure.nk - 1])

    def simulate_next(self) -> float:
        """Free-run prediction of y[k+1]: the output of the free-run state (before the predictor
        is ready, as a NARX's, of the encoder on the partly filled free-run delay line)."""
        x = self._model.encode(self._x_sim) if self._state is None else self._state
        y = self._out(float(self._model.output(x)))
        self._pending = (y - self._y_mean) / self._y_std
        return y


# -- training problems ------------------------------------------------------------------------


def _encode_t(p: dict, phi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """States (clamped) of regressors ``phi`` (..., d) and the encoder's tanh layer."""
    import torch

    t = torch.tanh(phi @ p["V1"].T + p["c1"])
    x = phi @ p["E"].T + t @ p["V2"].T + p["c2"]
    return x.clamp(-STATE_BOUND, STATE_BOUND), t


def _kron_eye(n: int, v: torch.Tensor) -> torch.Tensor:
    """``d (W v)_i / d W[l, j] = delta_il v_j`` for every row of ``v`` (..., m): (..., n, n m)."""
    import torch

    eye = torch.eye(n, dtype=v.dtype)
    return torch.einsum("il,...j->...ilj", eye, v).reshape(*v.shape[:-1], n, n * v.shape[-1])


def _encoder_sensitivity(p: dict, phi, x, t) -> torch.Tensor:
    """``d x / d theta_encoder`` (..., nx, P_e) of the encoder at regressors ``phi``."""
    import torch

    nx = x.shape[-1]
    H = p["V2"] * (1.0 - t * t)[..., None, :]  # (..., nx, he): d x / d (V1 phi + c1)
    lead = phi.shape[:-1]
    S = torch.cat(
        [
            _kron_eye(nx, phi),
            torch.einsum("...ih,...j->...ihj", H, phi).reshape(*lead, nx, -1),
            H,
            _kron_eye(nx, t),
            torch.eye(nx, dtype=phi.dtype).expand(*lead, nx, nx),
        ],
        dim=-1,
    )
    inside = (x.abs() < STATE_BOUND).to(phi.dtype)[..., None]
    return S * inside


def _output_encoder_jacobian(p: dict, phi, x, t, J) -> int:
    """Writes ``d (C . x) / d theta_encoder`` of the encoder at regressors ``phi`` (M, d) into
    the first columns of ``J`` (M, P); returns their count."""
    M, d = phi.shape
    nx, he = p["V2"].shape
    C = p["C"] * (x.abs() < STATE_BOUND).to(phi.dtype)  # (M, nx): a clamped state is fixed
    h = (C @ p["V2"]) * (1.0 - t * t)  # (M, he): d y / d (V1 phi + c1)
    i = 0
    for block in (
        (C[:, :, None] * phi[:, None, :]).reshape(M, nx * d),
        (h[:, :, None] * phi[:, None, :]).reshape(M, he * d),
        h,
        (C[:, :, None] * t[:, None, :]).reshape(M, nx * he),
        C,
    ):
        J[:, i : i + block.shape[1]] = block
        i += block.shape[1]
    return i


class _Windows:
    """Free-run outputs of windows, and their exact Jacobian by forward sensitivities.

    The encoder at each window's start gives the state, the state recursion runs ``horizon``
    steps: ``S[k+1] = M[k] S[k] + D[k]`` with ``M = d x[k+1] / d x[k]`` and ``D`` the direct
    derivatives by the state network's weights, ``S[0]`` the encoder's by its weights.
    """

    def __init__(
        self,
        z: np.ndarray,
        y_n: np.ndarray,
        structure: DelayStructure,
        dims: tuple[int, int, int],
        starts: np.ndarray,
        horizon: int,
        limits: tuple[float, float] | None,
    ) -> None:
        import torch

        from rig.ident.lm import DTYPE

        s = structure
        self.structure, self.dims, self.limits = s, dims, limits
        phi = regressors(z, y_n, s)  # row i is for sample n0 + i
        self.phi = torch.as_tensor(phi[starts - s.n0], dtype=DTYPE)  # (B, d)
        # Inputs of the steps k -> k + 1 of each window: z[k + 1 - nk], k = start .. start+T-2.
        idx = starts[None, :] + np.arange(horizon - 1)[:, None] + 1 - s.nk
        self.u = torch.as_tensor(z[idx], dtype=DTYPE)  # (T - 1, B, n_u)
        self.t = torch.as_tensor(y_n[starts[None, :] + np.arange(horizon)[:, None]], dtype=DTYPE)
        self.horizon = horizon
        self.n_params = n_params(s, *dims)

    def run(self, theta: torch.Tensor, keep: bool = False):
        """The outputs (T, B), normalised, clipped to the limits; with ``keep`` also the
        states (T, B, nx), the state network's tanh layer (T - 1, B, hidden) and the encoder's."""
        import torch

        nx = self.dims[0]
        p = split(theta, self.structure, *self.dims)
        x, te = _encode_t(p, self.phi)
        AW = torch.cat([p["A"], p["W1x"]]).T  # (nx, nx + hidden)
        # Input parts of every step at once.
        bu = self.u @ p["B"].T + p["b2"]
        au = self.u @ p["W1u"].T + p["b1"]
        xl, gl = [x], []
        W2T = p["W2"].T
        for k in range(self.horizon - 1):
            a = x @ AW
            g = torch.tanh(a[:, nx:] + au[k])
            x = (a[:, :nx] + bu[k] + g @ W2T).clamp(-STATE_BOUND, STATE_BOUND)
            xl.append(x)
            gl.append(g)
        xs = torch.stack(xl)
        gs = torch.stack(gl) if gl else torch.empty(0, *te.shape[:-1], p["b1"].shape[0])
        out = xs @ p["C"] + p["y0"][0]
        if self.limits is not None:
            out = out.clamp(*self.limits)
        return (out, xs, gs, te, p) if keep else out

    def jacobian(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The outputs (T, B) and their Jacobian (T, B, P)."""
        import torch

        out, xs, gs, te, p = self.run(theta, keep=True)
        nx, L, B = self.dims[0], self.horizon, self.phi.shape[0]
        dtype = out.dtype
        # The state network's derivatives for all steps at once.
        x, u = xs[:-1], self.u
        G = p["W2"] * (1.0 - gs * gs)[..., None, :]  # (L-1, B, nx, hidden)
        M = p["A"] + G @ p["W1x"]  # (L-1, B, nx, nx)
        D = torch.cat(
            [
                _kron_eye(nx, x),
                _kron_eye(nx, u),
                torch.einsum("kbih,kbj->kbihj", G, x).reshape(L - 1, B, nx, -1),
                torch.einsum("kbih,kbj->kbihj", G, u).reshape(L - 1, B, nx, -1),
                G,
                _kron_eye(nx, gs),
                torch.eye(nx, dtype=dtype).expand(L - 1, B, nx, nx),
            ],
            dim=-1,
        )
        inside = (xs[1:].abs() < STATE_BOUND).to(dtype)[..., None]  # a clamped state is fixed
        M, D = M * inside, D * inside
        Se = _encoder_sensitivity(p, self.phi, xs[0], te)  # (B, nx, P_e)
        Pe, Ps = Se.shape[-1], D.shape[-1]
        S = torch.zeros(B, nx, Pe + Ps, dtype=dtype)
        S[..., :Pe] = Se
        J = torch.empty(L, B, self.n_params, dtype=dtype)
        C = p["C"]
        J[0, :, : Pe + Ps] = C @ S
        for k in range(L - 1):
            S = M[k] @ S
            S[..., Pe:] += D[k]
            J[k + 1, :, : Pe + Ps] = C @ S
        J[..., Pe + Ps : Pe + Ps + nx] = xs
        J[..., -1] = 1.0
        if self.limits is not None:  # a limited output does not move with the weights
            lo, hi = self.limits
            J *= ((out > lo) & (out < hi)).to(dtype)[..., None]
        return out, J


class SimulationWindows:
    """LM problem (:class:`rig.ident.lm.Problem`): free-run residuals of windows of one segment.

    Windows of ``horizon`` samples start every ``stride`` samples from ``n0`` on (the last one
    ends at the segment's end), never beyond the segment: one problem per segment.
    """

    def __init__(
        self,
        z: np.ndarray,
        y_n: np.ndarray,
        structure: DelayStructure,
        dims: tuple[int, int, int],
        horizon: int,
        stride: int | None = None,
        limits: tuple[float, float] | None = None,
    ) -> None:
        from rig.ident.lm import windows

        n = len(y_n)
        horizon = min(horizon, n - structure.n0)
        self.starts = windows(n, structure.n0, horizon, stride)
        self.windows = _Windows(z, y_n, structure, dims, self.starts, horizon, limits)
        self.horizon = horizon
        self.n_params = self.windows.n_params

    def residuals(self, theta: torch.Tensor, jac: bool = True):
        import torch

        w = self.windows
        if not jac:
            with torch.no_grad():
                return (w.run(theta) - w.t).reshape(-1), None
        with torch.no_grad():
            out, J = w.jacobian(theta)
        return (out - w.t).reshape(-1), J.reshape(out.numel(), -1)


def segment_windows(
    pairs: Sequence[tuple[np.ndarray, np.ndarray]],
    structure: DelayStructure,
    dims: tuple[int, int, int],
    horizon: int,
    limits: tuple[float, float] | None,
    stride: int | None = None,
) -> Problem:
    """One LM problem over normalised segments ``(z, y_n)``: each segment's windows side by
    side (:class:`rig.ident.lm.Segments`), no window across a border."""
    from rig.ident.lm import Segments

    parts: list[Problem] = [
        SimulationWindows(z, yn, structure, dims, horizon, stride, limits) for z, yn in pairs
    ]
    return parts[0] if len(parts) == 1 else Segments(parts)


class EncoderProblem:
    """LM problem: one-step residuals, the output of the encoded state at every sample."""

    def __init__(
        self,
        x: np.ndarray,
        target: np.ndarray,
        structure: DelayStructure,
        dims: tuple[int, int, int],
        limits: tuple[float, float] | None = None,
    ) -> None:
        import torch

        from rig.ident.lm import DTYPE

        self.phi = torch.as_tensor(x, dtype=DTYPE)
        self.t = torch.as_tensor(target, dtype=DTYPE)
        self.structure, self.dims, self.limits = structure, dims, limits
        self.n_params = n_params(structure, *dims)

    def residuals(self, theta: torch.Tensor, jac: bool = True):
        import torch

        with torch.no_grad():
            p = split(theta, self.structure, *self.dims)
            x, te = _encode_t(p, self.phi)
            y = x @ p["C"] + p["y0"][0]
            if self.limits is not None:
                y = y.clamp(*self.limits)
            r = y - self.t
            if not jac:
                return r, None
            J = torch.zeros(len(r), self.n_params, dtype=r.dtype)
            _output_encoder_jacobian(p, self.phi, x, te, J)
            nx = self.dims[0]
            J[:, -1 - nx : -1] = x
            J[:, -1] = 1.0
            if self.limits is not None:
                J *= ((y > self.limits[0]) & (y < self.limits[1])).to(r.dtype)[:, None]
            return r, J


def init_theta(
    rng: np.random.Generator, structure: DelayStructure, dims: tuple[int, int, int]
) -> np.ndarray:
    """A random start: a contracting linear state part, small networks, a random encoder."""
    nx, he, hf = dims
    d, nu = structure.d, structure.n_u
    parts = {
        "E": rng.normal(0.0, 1.0 / math.sqrt(d), (nx, d)),
        "V1": rng.normal(0.0, 1.0 / math.sqrt(d), (he, d)),
        "c1": rng.normal(0.0, 0.5, he),
        "V2": rng.normal(0.0, 0.1 / math.sqrt(he), (nx, he)),
        "c2": np.zeros(nx),
        "A": 0.5 * np.eye(nx) + rng.normal(0.0, 0.1 / math.sqrt(nx), (nx, nx)),
        "B": rng.normal(0.0, 1.0 / math.sqrt(nu), (nx, nu)),
        "W1x": rng.normal(0.0, 1.0 / math.sqrt(nx + nu), (hf, nx)),
        "W1u": rng.normal(0.0, 1.0 / math.sqrt(nx + nu), (hf, nu)),
        "b1": rng.normal(0.0, 0.5, hf),
        "W2": rng.normal(0.0, 0.1 / math.sqrt(hf), (nx, hf)),
        "b2": np.zeros(nx),
        "C": rng.normal(0.0, 1.0 / math.sqrt(nx), nx),
        "y0": np.zeros(1),
    }
    return np.concatenate([parts[k].reshape(-1) for k in ARRAYS])


def _rms(problem: Problem):
    return lambda th: float(problem.residuals(th, jac=False)[0].square().mean().sqrt())


def train_ss_segments(
    segments: Sequence[tuple[np.ndarray, np.ndarray]],
    cfg: TrainConfig,
    *,
    validation: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
    dt: float = STEP_S,
) -> StateSpaceModel:
    """A state-space model trained on ``segments`` (as :func:`rig.ident.train.train_narx_segments`).

    ``cfg`` is a :class:`rig.ident.train.TrainConfig`: ``na``/``nb``/``nk`` the encoder's delay
    lines, ``state_size`` the states, ``encoder_hidden`` the encoder's tanh units, ``hidden``
    the state network's sizes to choose from, ``restarts`` per size. Each candidate is fitted
    one step ahead for ``max_iter`` LM iterations (the encoder and output map), then on the
    free-run windows of each of ``horizons`` for ``sim_max_iter`` iterations (stacked with the
    one-step residuals at ``one_step_weight``), stopped early on the free run of the held-out
    segments (the last ``val_fraction`` of each, or ``validation``). A candidate whose free run
    does not settle at held inputs (from both output ends; at one level with
    ``unique_steady_state``) is rejected; the held-out free-run RMSE selects among the rest.
    """
    import torch

    from rig.ident.lm import DTYPE, levenberg_marquardt
    from rig.ident.train import (
        _lm_info,
        _regularise,
        free_run_stages,
        prepare_segments,
        settles_at_held_inputs,
    )

    data = prepare_segments(segments, cfg, validation)
    s, norm, limits_n = data.structure, data.norm, data.limits_n
    if cfg.mode != "simulation":
        raise ConfigError("the state-space model class trains on simulation error only (mode)")
    rng = np.random.default_rng(cfg.seed)
    best = None
    candidates = []
    reference = data.val if data.val is not None else data.train
    spread = float(np.std(np.concatenate([yn[s.n0 :] for _, yn in reference]))) or 1.0

    for hidden in cfg.hidden:
        dims = (int(cfg.state_size), int(cfg.encoder_hidden), int(hidden))
        x_t = np.vstack([regressors(z, yn, s) for z, yn in data.train])
        t_t = np.concatenate([yn[s.n0 :] for _, yn in data.train])
        one = EncoderProblem(x_t, t_t, s, dims, limits_n)
        # Training windows tile each segment (stride = horizon): overlapping ones (stride
        # horizon / 2) cost twice the Jacobian rows for the same held-out criterion, measured.
        sims = [segment_windows(data.train, s, dims, h, limits_n, h) for h in cfg.horizons]
        # The criterion: the free run of each whole held-out (else training) segment.
        longest = max(len(yn) for _, yn in reference)
        crit_problem = segment_windows(reference, s, dims, longest, limits_n)
        v_sim = _rms(crit_problem) if data.val is not None else None
        for restart in range(cfg.restarts):
            theta = torch.as_tensor(init_theta(rng, s, dims), dtype=DTYPE)
            info: dict[str, Any] = {}
            if cfg.max_iter > 0:
                res = levenberg_marquardt(
                    _regularise(one, cfg.l2),
                    theta,
                    max_iter=cfg.max_iter,
                    patience=cfg.patience,
                    progress=cfg.progress,
                    desc=f"LM ss one-step H={hidden} #{restart + 1}",
                )
                theta, info["one_step"] = res.theta, _lm_info(res)
            theta = free_run_stages(
                theta, sims, one, cfg, v_sim, info, f"ss H={hidden} #{restart + 1}"
            )
            crit = _rms(crit_problem)(theta)
            if not math.isfinite(crit):
                crit = math.inf
            candidate = StateSpaceModel.from_theta(
                theta.numpy(), s, norm, dt, dims, cfg.output_limits
            )
            if not settles_at_held_inputs(
                candidate, data.u_all, data.y_all, cfg.unique_steady_state
            ):
                log.info(
                    "ss H=%d restart %d: its free run does not settle (at one level) at held "
                    "inputs; rejected",
                    hidden,
                    restart,
                )
                crit = math.inf
            fit = 100.0 * (1.0 - crit / spread)
            candidates.append(
                {
                    "hidden": hidden,
                    "restart": restart,
                    "criterion": crit * norm.y_std,
                    "criterion_fit_percent": fit,
                }
            )
            if best is None or crit < best[0]:
                best = (crit, dims, theta, info)
            if cfg.accept_fit_percent is not None and fit >= cfg.accept_fit_percent:
                break
    assert best is not None, "TrainConfig asks for at least one hidden size and restart"
    crit, dims, theta, info = best
    meta = {
        "mode": cfg.mode,
        "model_class": KIND,
        "selection": "validation" if data.val is not None else "training",
        "criterion_rmse": crit * norm.y_std,
        "candidates": candidates,
        "lm": info,
        "train_sha256": data_hash(data.u_all, data.y_all),
        "n_train": len(data.y_all),
        "config": {k: v for k, v in asdict(cfg).items() if k not in ("progress", "extra")},
        "n_params": n_params(s, *dims),
    }
    return StateSpaceModel.from_theta(theta.numpy(), s, norm, dt, dims, cfg.output_limits, meta)
