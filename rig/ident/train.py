"""Training of NARX models: restarts, hidden-size selection, one-step and simulation-error LM."""

from __future__ import annotations

import itertools
import logging
import math
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from rig.errors import ConfigError
from rig.ident.delays import (
    DelayModel,
    DelayStructure,
    Normalisation,
    check_pair,
    data_hash,
    regressors,
)
from rig.ident.lm import (
    DTYPE,
    OneStepProblem,
    Problem,
    Regularised,
    Segments,
    SimulationProblem,
    Stacked,
    levenberg_marquardt,
)
from rig.ident.narx import NarxModel, n_params
from rig.ident.recipe import MODEL_CLASSES
from rig.vocab import STEP_S

log = logging.getLogger(__name__)

MODES = ("one_step", "simulation")
#: Model classes a TrainConfig can name: the paper's NARX, or a neural state-space model
#: (rig.ident.statespace).
NARX, SS = MODEL_CLASSES

#: Starting parameters for a candidate: ``init(norm, structure, hidden, rng) -> theta``, the flat
#: vector ``[W1 (hidden x d), b1, w2, b2]`` of :meth:`NarxModel.from_theta` in normalised units.
Initialiser = Callable[[Normalisation, DelayStructure, int, np.random.Generator], np.ndarray]


@dataclass
class TrainConfig:
    """How to train a NARX model; the defaults follow the paper where it says anything."""

    na: int = 10
    nb: int = 9
    nk: int = 1
    hidden: tuple[int, ...] = (4, 8)
    restarts: int = 3
    #: Skip a hidden size's remaining restarts once a candidate's criterion fit reaches this (%).
    accept_fit_percent: float | None = None
    mode: str = "one_step"
    max_iter: int = 150
    sim_max_iter: int = 60
    horizons: tuple[int, ...] = (100,)
    patience: int = 8
    l2: float = 0.0
    one_step_weight: float = 0.0
    val_fraction: float = 0.2
    output_limits: tuple[float, float] | None = None
    #: Reject candidates whose free run settles at two levels at one held input (a spurious
    #: fixed point), as well as those that do not settle.
    unique_steady_state: bool = False
    #: The presets this network trains on (bare names, e.g. ``apc-id``); empty: every record
    #: named as a training set of its kind (rig.ident.pipeline.training_records).
    training_sets: tuple[str, ...] = ()
    seed: int = 0
    progress: bool = True
    #: ``narx`` (the paper's network) or ``ss`` (a neural state-space model; it reads
    #: ``state_size`` and ``encoder_hidden``, ``hidden`` sizes its state network and ``na``/
    #: ``nb``/``nk`` its encoder's delay lines; rig.ident.statespace).
    model_class: str = NARX
    state_size: int = 4
    encoder_hidden: int = 8
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"training mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if not self.hidden or min(self.hidden) < 1:
            raise ConfigError(f"hidden sizes must be positive integers, got {self.hidden}")
        if self.restarts < 1:
            raise ConfigError(f"restarts must be >= 1, got {self.restarts}")
        if not 0.0 <= self.val_fraction < 0.9:
            raise ConfigError(f"val_fraction must be in [0, 0.9), got {self.val_fraction}")
        if self.model_class not in MODEL_CLASSES:
            raise ConfigError(
                f"model class must be one of {', '.join(MODEL_CLASSES)}, got {self.model_class!r}"
            )
        if self.model_class == SS and self.mode != "simulation":
            raise ConfigError(
                "the ss model class trains on simulation error only (mode simulation)"
            )
        if self.state_size < 1 or self.encoder_hidden < 1:
            raise ConfigError(
                f"state_size and encoder_hidden must be >= 1, got {self.state_size}, "
                f"{self.encoder_hidden}"
            )


def _init_theta(rng: np.random.Generator, hidden: int, d: int) -> torch.Tensor:
    W1 = rng.normal(0.0, 1.0 / math.sqrt(d), (hidden, d))
    b1 = rng.normal(0.0, 0.5, hidden)
    w2 = rng.normal(0.0, 1.0 / math.sqrt(hidden), hidden)
    return torch.as_tensor(np.concatenate([W1.reshape(-1), b1, w2, [0.0]]), dtype=DTYPE)


def _split(u: np.ndarray, y: np.ndarray, fraction: float, n0: int):
    n = len(y)
    n_val = round(n * fraction)
    if n_val == 0:
        return (u, y), None
    if n - n_val <= 3 * n0 or n_val <= 3 * n0:
        raise ConfigError(f"{n} samples are too few to hold out {fraction:.0%} for validation")
    return (u[: n - n_val], y[: n - n_val]), (u[n - n_val :], y[n - n_val :])


Segment = tuple[np.ndarray, np.ndarray]


def train_narx(
    u: np.ndarray,
    y: np.ndarray,
    config: TrainConfig | None = None,
    *,
    u_val: np.ndarray | None = None,
    y_val: np.ndarray | None = None,
    dt: float = STEP_S,
    init: Initialiser | None = None,
) -> NarxModel:
    """Train a NARX model on ``u`` (N, n_u) -> ``y`` (N,).

    Validation data select the hidden size and restart and stop LM early; without
    it the last ``val_fraction`` of the record is held out (0 selects on training
    error). In ``simulation`` mode every candidate is first trained one-step-ahead,
    then refined by LM on free-run windows of increasing ``horizons``. ``init`` replaces
    the random start of every candidate (for example a smaller model's network, to warm start).
    """
    validation = [(u_val, y_val)] if u_val is not None and y_val is not None else None
    return train_narx_segments([(u, y)], config, validation=validation, dt=dt, init=init)


@contextmanager
def one_thread() -> Iterator[None]:
    """Torch on one thread while training: its problems are small and dense, and one thread
    is faster on them. The BLAS libraries keep their own thread count, for the Gram matrix
    (:func:`rig.ident.lm.gram_matrix`)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def train_narx_segments(
    segments: Sequence[Segment],
    config: TrainConfig | None = None,
    *,
    validation: Sequence[Segment] | None = None,
    dt: float = STEP_S,
    init: Initialiser | None = None,
) -> NarxModel:
    """:func:`train_narx` as one training problem over several records or segments ``(u, y)``.

    No regressor, free-run window or delay line crosses from one segment into the next: every
    objective is the residuals of each segment side by side, each free run starts from that
    segment's measured outputs. The normalisation is fitted on all training samples together.
    Without ``validation`` segments, the last ``val_fraction`` of each segment is held out.
    On one segment this is :func:`train_narx`, to the bit.
    """
    if not segments:
        raise ConfigError("training needs at least one segment")
    cfg = config or TrainConfig()
    with one_thread():
        return _train(segments, cfg, validation, dt, init)


def _joined(parts: list) -> Problem:
    """One problem of ``parts``' residuals side by side (the part itself when there is one)."""
    return parts[0] if len(parts) == 1 else Segments(parts)


def _cat(arrays: list[np.ndarray]) -> np.ndarray:
    return arrays[0] if len(arrays) == 1 else np.concatenate(arrays)


@dataclass
class SegmentData:
    """Training segments made ready for any model class (:func:`prepare_segments`).

    ``train`` and ``val`` are normalised ``(z, y_n)`` pairs, one per segment (``val`` the
    held-out ones, ``None`` when nothing is held out); ``u_all``/``y_all`` every training
    sample (held-out parts included) for the settle check and the data hash.
    """

    structure: DelayStructure
    norm: Normalisation
    train: list[tuple[np.ndarray, np.ndarray]]
    val: list[tuple[np.ndarray, np.ndarray]] | None
    u_all: np.ndarray
    y_all: np.ndarray
    limits_n: tuple[float, float] | None


def prepare_segments(
    segments: Sequence[Segment], cfg: TrainConfig, validation: Sequence[Segment] | None
) -> SegmentData:
    """Checks, hold-outs and the normalisation shared by every model class's training.

    Without ``validation`` the last ``val_fraction`` of each segment is held out; the
    normalisation is fitted on the training samples of all segments together.
    """
    first = np.asarray(segments[0][0], dtype=float)
    structure = DelayStructure(cfg.na, cfg.nb, cfg.nk, 1 if first.ndim == 1 else first.shape[1])
    pairs = [check_pair(np.asarray(u, dtype=float), y, structure) for u, y in segments]
    if validation is not None:
        train = pairs
        val: list[Segment] | None = [check_pair(uv, yv, structure) for uv, yv in validation]
    else:
        split = [_split(u2, y2, cfg.val_fraction, structure.n0) for u2, y2 in pairs]
        train = [t for t, _ in split]
        held = [v for _, v in split if v is not None]
        val = held or None
    u_all, y_all = _cat([u2 for u2, _ in pairs]), _cat([y2 for _, y2 in pairs])
    norm = Normalisation.fit(_cat([u2 for u2, _ in train]), _cat([y2 for _, y2 in train]))
    limits_n = None
    if cfg.output_limits is not None:
        lo, hi = cfg.output_limits
        limits_n = (float(norm.y(np.asarray(lo))), float(norm.y(np.asarray(hi))))

    def normalised(pairs: list[Segment]) -> list[tuple[np.ndarray, np.ndarray]]:
        return [(norm.u(u2), norm.y(y2)) for u2, y2 in pairs]

    return SegmentData(
        structure,
        norm,
        normalised(train),
        None if val is None else normalised(val),
        u_all,
        y_all,
        limits_n,
    )


def train_segments(
    segments: Sequence[Segment],
    config: TrainConfig | None = None,
    *,
    validation: Sequence[Segment] | None = None,
    dt: float = STEP_S,
    init: Initialiser | None = None,
) -> DelayModel:
    """The model class ``config.model_class`` names, trained on ``segments``.

    ``narx``: :func:`train_narx_segments`; ``ss``: :func:`rig.ident.statespace.
    train_ss_segments` (``init``, a NARX warm start, is refused for it).
    """
    cfg = config or TrainConfig()
    if cfg.model_class == NARX:
        return train_narx_segments(segments, cfg, validation=validation, dt=dt, init=init)
    if init is not None:
        raise ConfigError("a warm start (init) is a NARX network's; the ss class has none")
    from rig.ident.statespace import train_ss_segments

    with one_thread():
        return train_ss_segments(segments, cfg, validation=validation, dt=dt)


def _train(
    segments: Sequence[Segment],
    cfg: TrainConfig,
    validation: Sequence[Segment] | None,
    dt: float,
    init: Initialiser | None,
) -> NarxModel:
    if cfg.model_class != NARX:
        raise ConfigError(
            f"train_narx trains NARX networks; use train_segments for {cfg.model_class}"
        )
    data = prepare_segments(segments, cfg, validation)
    structure, norm, limits_n = data.structure, data.norm, data.limits_n
    u_all, y_all = data.u_all, data.y_all

    def prepare(pair):
        z, yn = pair
        return z, yn, regressors(z, yn, structure), yn[structure.n0 :]

    prepared = [prepare(pair) for pair in data.train]
    x_t = np.vstack([p[2] for p in prepared]) if len(prepared) > 1 else prepared[0][2]
    tgt_t = _cat([p[3] for p in prepared])
    prepared_val = [prepare(pair) for pair in data.val] if data.val is not None else None

    def sim_parts(hidden: int, data, horizon: int | None = None) -> Problem:
        return _joined(
            [
                SimulationProblem(z, yn, structure, hidden, horizon or len(yn), limits=limits_n)
                for z, yn, _, _ in data
            ]
        )

    def one_step_val(hidden):
        if prepared_val is None:
            return None
        xv = (
            np.vstack([p[2] for p in prepared_val]) if len(prepared_val) > 1 else prepared_val[0][2]
        )
        p = OneStepProblem(xv, _cat([p[3] for p in prepared_val]), hidden)
        return lambda th: float(p.residuals(th, jac=False)[0].square().mean().sqrt())

    def sim_val(hidden):
        if prepared_val is None:
            return None
        p = sim_parts(hidden, prepared_val)
        return lambda th: float(p.residuals(th, jac=False)[0].square().mean().sqrt())

    # The criterion's data (held-out, else training) set the scale of its fit percentage.
    reference = prepared_val if prepared_val is not None else prepared
    spread = float(np.std(_cat([yn[structure.n0 :] for _, yn, _, _ in reference]))) or 1.0
    rng = np.random.default_rng(cfg.seed)
    best = None  # (criterion, hidden, theta, info)
    candidates = []
    for hidden in cfg.hidden:
        one_problem = OneStepProblem(x_t, tgt_t, hidden)
        sim_problems = [sim_parts(hidden, prepared, h) for h in cfg.horizons]
        v_one, v_sim = one_step_val(hidden), sim_val(hidden)
        full_sim = sim_parts(hidden, prepared)
        for restart in range(cfg.restarts):
            if init is None:
                theta0 = _init_theta(rng, hidden, structure.d)
            else:
                theta0 = torch.as_tensor(
                    np.asarray(init(norm, structure, hidden, rng), dtype=float), dtype=DTYPE
                )
                if theta0.shape != (n_params(hidden, structure.d),):
                    raise ConfigError(
                        f"init gave {tuple(theta0.shape)} parameters, a {hidden}-unit network on "
                        f"{structure.d} regressors has {n_params(hidden, structure.d)}"
                    )
            res = levenberg_marquardt(
                _regularise(one_problem, cfg.l2),
                theta0,
                max_iter=cfg.max_iter,
                validate=v_one,
                patience=cfg.patience,
                progress=cfg.progress,
                desc=f"LM one-step H={hidden} #{restart + 1}",
            )
            theta, info = res.theta, {"one_step": _lm_info(res)}
            if cfg.mode == "simulation":
                theta = free_run_stages(
                    theta, sim_problems, one_problem, cfg, v_sim, info, f"H={hidden} #{restart + 1}"
                )
                crit_fn = v_sim or (
                    lambda th, p=full_sim: float(
                        p.residuals(th, jac=False)[0].square().mean().sqrt()
                    )
                )
            else:
                crit_fn = v_one or (
                    lambda th, p=one_problem: float(
                        p.residuals(th, jac=False)[0].square().mean().sqrt()
                    )
                )
            crit = crit_fn(theta)
            if not math.isfinite(crit):
                crit = math.inf
            if not _settles(
                theta.numpy(),
                hidden,
                structure,
                norm,
                u_all,
                y_all,
                dt,
                cfg.output_limits,
                cfg.unique_steady_state,
            ):
                log.info(
                    "H=%d restart %d: its free run does not settle (at one level) at held inputs;"
                    " rejected",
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
            log.debug(
                "H=%d restart %d: criterion %.4g (fit %.1f %%)",
                hidden,
                restart,
                crit * norm.y_std,
                fit,
            )
            if best is None or crit < best[0]:
                best = (crit, hidden, theta, info)
            if cfg.accept_fit_percent is not None and fit >= cfg.accept_fit_percent:
                break
    assert best is not None, "TrainConfig asks for at least one hidden size and restart"
    crit, hidden, theta, info = best
    meta = {
        "mode": cfg.mode,
        "selection": "validation" if data.val is not None else "training",
        "criterion_rmse": crit * norm.y_std,
        "candidates": candidates,
        "lm": info,
        "train_sha256": data_hash(u_all, y_all),
        "n_train": len(y_all),
        "config": {k: v for k, v in asdict(cfg).items() if k not in ("progress", "extra")},
        "n_params": n_params(hidden, structure.d),
    }
    return NarxModel.from_theta(theta.numpy(), hidden, structure, norm, dt, cfg.output_limits, meta)


#: Held inputs the settling check tries per input (quantiles of the training inputs), and steps.
SETTLE_LEVELS = 7
SETTLE_STEPS = 400
#: With several inputs the check also holds every combination of their levels over the
#: samples where the inputs dwelled: within this share of each input's range over the
#: STEADY_HALF_WINDOW samples either side (a low-passed step over- and undershoots, and a
#: level the input only rang through is no duty the unit is held at). Fewer than
#: STEADY_MIN_SAMPLES such samples: the levels of all samples.
STEADY_TOLERANCE = 0.005
STEADY_HALF_WINDOW = 10
STEADY_MIN_SAMPLES = 100


def _settles(
    theta: np.ndarray,
    hidden: int,
    structure: DelayStructure,
    norm: Normalisation,
    u: np.ndarray,
    y: np.ndarray,
    dt: float,
    limits: tuple[float, float] | None,
    unique: bool = False,
) -> bool:
    """:func:`settles_at_held_inputs` for a candidate's parameter vector."""
    return settles_at_held_inputs(
        NarxModel.from_theta(theta, hidden, structure, norm, dt, limits), u, y, unique
    )


#: With ``unique``: the levels settled from both ends may differ by this share of the range.
UNIQUE_TOLERANCE = 0.02


def steady_inputs(u: np.ndarray) -> np.ndarray:
    """The rows of the inputs ``u`` (``(N, n_u)``) at which every input dwelled
    (:data:`STEADY_TOLERANCE` over :data:`STEADY_HALF_WINDOW` samples either side); all rows
    when fewer than :data:`STEADY_MIN_SAMPLES` did."""
    w = STEADY_HALF_WINDOW
    if len(u) <= 2 * w:
        return u
    windows = np.lib.stride_tricks.sliding_window_view(u, 2 * w + 1, axis=0)
    spread = windows.max(axis=-1) - windows.min(axis=-1)
    # a held input's float ripple from the zero-phase filter (1e-14) is steady too
    limit = STEADY_TOLERANCE * np.ptp(u, axis=0) + 1e-9 * (1.0 + np.abs(u).max(axis=0))
    rows = u[w : len(u) - w][np.all(spread <= limit, axis=1)]
    return rows if len(rows) >= STEADY_MIN_SAMPLES else u


def settles_at_held_inputs(
    model: DelayModel, u: np.ndarray, y: np.ndarray, unique: bool = False
) -> bool:
    """Whether ``model``'s free run settles at held inputs, from the lowest and highest output.

    A network can fit its training record ``u``, ``y`` in free run and still run away, or
    oscillate, where the record only passed through: at steady duties. Each held input (every
    input at the same quantile of its training values; with several inputs also every
    combination of their quantiles over the samples where they dwelled, :func:`steady_inputs`:
    a network can settle along that diagonal and oscillate at other duty pairs) is run from
    both ends of the output range; the last 20 steps must move less than 1 % of that range
    and stay off the output limits. With ``unique``, both runs must also end within
    :data:`UNIQUE_TOLERANCE` of the range of each other: one steady state per held input, no
    spurious second fixed point.
    """
    u = np.asarray(u, dtype=float)
    u = u[:, None] if u.ndim == 1 else u
    structure, limits = model.structure, model.output_limits
    lo, hi = float(np.min(y)), float(np.max(y))
    span = hi - lo or 1.0
    quantiles = np.linspace(0.0, 1.0, SETTLE_LEVELS)
    levels = [np.quantile(u, q, axis=0) for q in quantiles]
    if u.shape[1] > 1:
        dwelled = steady_inputs(u)
        per_input = [np.quantile(dwelled[:, j], quantiles) for j in range(u.shape[1])]
        levels += [np.array(pair) for pair in itertools.product(*per_input)]
    for level in levels:
        held = np.tile(level, (SETTLE_STEPS, 1))
        ends = []
        for start in (lo, hi):
            run = model.simulate(held, np.full(structure.n0, start))
            tail = run[-20:]
            if not np.all(np.isfinite(tail)) or np.ptp(tail) > 0.01 * span:
                return False
            if limits is not None and (
                np.min(tail) <= limits[0] + 1e-9 or np.max(tail) >= limits[1] - 1e-9
            ):
                return False
            ends.append(float(tail[-1]))
        if unique and abs(ends[0] - ends[1]) > UNIQUE_TOLERANCE * span:
            return False
    return True


def free_run_stages(
    theta: torch.Tensor,
    sims: Sequence[Problem],
    one_step: Problem,
    cfg: TrainConfig,
    validate: Callable[[torch.Tensor], float] | None,
    info: dict,
    label: str,
) -> torch.Tensor:
    """LM on the free-run problems of ``cfg.horizons`` in turn, from ``theta``; the result.

    Each stage stacks ``one_step`` at ``cfg.one_step_weight`` (keeping the one-step
    predictions good as well) and records its LM summary in ``info`` as ``simulation_<h>``.
    """
    for h, problem in zip(cfg.horizons, sims, strict=True):
        objective: Problem = problem
        if cfg.one_step_weight > 0:
            objective = Stacked([(problem, 1.0), (one_step, cfg.one_step_weight)])
        res = levenberg_marquardt(
            _regularise(objective, cfg.l2),
            theta,
            max_iter=cfg.sim_max_iter,
            validate=validate,
            patience=cfg.patience,
            progress=cfg.progress,
            desc=f"LM free-run L={h} {label}",
        )
        theta = res.theta
        info[f"simulation_{h}"] = _lm_info(res)
    return theta


def _regularise(problem, l2: float):
    return Regularised(problem, l2) if l2 > 0 else problem


def _lm_info(res) -> dict:
    return {
        "iterations": res.n_iter,
        "stop": res.reason,
        "cost": res.cost,
        "val_rmse_normalised": None if math.isnan(res.val) else res.val,
    }
