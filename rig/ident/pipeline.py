"""The identification campaign: train MPC and APC models, baselines, combine, evaluate, save.

Training records are the ``mpc-id`` and ``apc-id`` experiments (or, for logs
without presets, the first record of each kind), and, when present, the
``combined-id`` experiment for the coupled part of the combined RNN model (never a
validation record). Every record, training ones included, is evaluated one-step-ahead
and in free run for the RNN, ARX and Hammerstein families. When the combined RNN
has a coupled part, it and the paper's Fig. 6 min-rule of its MPC and APC parts
are also evaluated on every record (the observer runs the combined model on every
experiment). Metrics are keyed ``{dataset: {model: {mode: {...}}}}``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from rig.errors import ConfigError
from rig.ident.baselines import fit_arx, fit_hammerstein, refit_output_error
from rig.ident.combined import CombinedModel
from rig.ident.dataset import Record, record_from_arrays
from rig.ident.delays import DelayStructure, Normalisation
from rig.ident.filtering import prefilter_header
from rig.ident.metrics import error_metrics
from rig.ident.modelfile import save_model
from rig.ident.narx import NarxModel
from rig.ident.train import Initialiser, TrainConfig, train_narx

log = logging.getLogger(__name__)

#: ``arx`` and ``hammerstein`` by least squares (the issue's baselines), ``*_oe`` refitted on free-run error.
FAMILIES = ("rnn", "arx", "hammerstein", "arx_oe", "hammerstein_oe")
MODES = ("one_step", "free_run")
#: Paper defaults for the delays (Sec. 4): MPC 9 input / 10 output, APC 8 / 9.
PAPER_DELAYS = {"mpc": (10, 9), "apc": (9, 8)}
#: The seven presets, in the paper's figure order (Figs. 9-15).
PAPER_ORDER = ("mpc-id", "mpc-slow", "mpc-step", "apc-id", "apc-slow", "apc-step", "combined")
#: Free runs are limited to the training pressure range widened by this share of its span
#: (every model, baselines too): the pressure cannot leave what supply and tank allow.
LIMIT_MARGIN = 0.05
#: Campaign order for offline simulation (experiment i uses seed + i): training sets first.
CAMPAIGN_ORDER = (
    "mpc-id",
    "apc-id",
    "combined-id",
    "mpc-slow",
    "mpc-step",
    "apc-slow",
    "apc-step",
    "combined",
)
#: The coupled combined model's training preset (both duties varying), beyond the paper.
COUPLED_TRAINING = "combined-id"


#: Weight of the one-step objective stacked with the free-run one. APC 0.5: one-step p99 on
#: validation 5 went 0.242 / 0.202 / 0.181 / 0.127 bar for 0.1 / 0.3 / 0.5 / 1.0, while 1.0 biased
#: the APC validations (p99 0.39-0.42 bar); free runs barely moved (docs/benchmarks.md).
ONE_STEP_WEIGHT = {"mpc": 0.1, "apc": 0.5, "combined": 0.5}
#: The coupled part (inputs PCSV and SOL duty): the APC delays, 8 hidden units, and only 3
#: one-step LM iterations before the free-run stages: a fully one-step-trained network on the
#: zero-phase filtered data runs away in free run (held-out fit below -100 %) and the
#: validation-stopped free-run stages then never leave it. It starts from the trained APC
#: network (:func:`apc_warm_start`).
COUPLED = {"delays": (9, 8), "hidden": (8,), "max_iter": 3}
#: MPC and APC: up to this many seeded restarts, stopping at the first whose held-out free-run
#: fit reaches ACCEPT_FIT_PERCENT. At campaign seed 0 the first restart is accepted; at training
#: seeds 1 and 2 the first APC network ran away in free run (held-out RMSE 4.7 bar against 0.31).
RESTARTS = 3
ACCEPT_FIT_PERCENT = 50.0


def default_config(kind: str, **overrides) -> TrainConfig:
    """Training settings tuned on the default plant (see docs/benchmarks.md).

    Restarts stop at the first network that simulates (:data:`ACCEPT_FIT_PERCENT`): further
    restarts of a good one never won on the default campaign (MPC within 1.5 %) and each one
    costs as much again. The coupled part has one start, the trained APC network.
    """
    if kind not in ONE_STEP_WEIGHT:
        raise ConfigError(
            f"no training defaults for model kind {kind!r} (kinds: {', '.join(ONE_STEP_WEIGHT)})"
        )
    na, nb = COUPLED["delays"] if kind == "combined" else PAPER_DELAYS[kind]
    hidden, max_iter = (6,), 40
    if kind == "combined":  # its short one-step stage only precedes the free-run stages
        hidden = COUPLED["hidden"]
        max_iter = max_iter if overrides.get("mode") == "one_step" else COUPLED["max_iter"]
    base = TrainConfig(
        na=na,
        nb=nb,
        nk=1,
        hidden=hidden,
        restarts=1 if kind == "combined" else RESTARTS,
        accept_fit_percent=ACCEPT_FIT_PERCENT,
        mode="simulation",
        max_iter=max_iter,
        sim_max_iter=30,
        horizons=(50, 200, 1000),
        patience=8,
        val_fraction=0.2,
        one_step_weight=ONE_STEP_WEIGHT[kind],
    )
    return replace(base, **overrides)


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
                f"coupled part: {hidden} hidden units cannot start from the {apc.hidden}-unit APC network"
            )
        na, taps = structure.na, structure.n_taps
        lags, lag_taps = min(na, s0.na), min(taps, s0.n_taps)
        # x0 = a x + c per regressor: the APC's normalised lags and SOL taps from the coupled part's.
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


@dataclass
class Identified:
    """Everything one campaign produced."""

    models: dict[str, dict[str, object]]  # kind -> family -> model
    combined: dict[str, CombinedModel]  # family -> combined model
    metrics: dict[str, dict[str, dict[str, dict[str, float]]]]
    records: list[Record]
    seconds: dict[str, float] = field(default_factory=dict)
    predictions: dict[str, dict[str, dict[str, np.ndarray]]] = field(default_factory=dict)
    #: When the combined RNN has a coupled part: the combined RNN (what the observer runs) and the
    #: paper's Fig. 6 min-rule of its MPC and APC parts on every record, inputs PCSV and SOL duty,
    #: ``{dataset: {mode: metrics}}``; and the min-rule's predictions on the combined records.
    combined_metrics: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)
    min_rule_metrics: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)
    min_rule_predictions: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)


def training_range(y: np.ndarray, margin: float = LIMIT_MARGIN) -> tuple[float, float]:
    """The pressure range seen in training, widened by ``margin`` of its span on each side."""
    lo, hi = float(np.min(y)), float(np.max(y))
    return lo - margin * (hi - lo), hi + margin * (hi - lo)


def training_records(records: list[Record]) -> dict[str, Record]:
    """The MPC and APC training records, and the coupled model's (key ``combined``) if there is one.

    A clear error if the MPC or APC record is missing, or any is ambiguous. The coupled
    model trains only on a record named as a training set (``combined-id``), never on a
    combined validation.
    """
    chosen: dict[str, Record] = {}
    for kind in ("mpc", "apc"):
        of_kind = [r for r in records if r.kind == kind]
        named = [r for r in of_kind if r.is_training]
        if len(named) > 1:
            raise ConfigError(
                f"more than one {kind.upper()} training log: {', '.join(r.source for r in named)}"
            )
        pick = named[0] if named else (of_kind[0] if of_kind else None)
        if pick is None:
            hold = "SOL at 100 %" if kind == "mpc" else "PCSV at 10 %"
            raise ConfigError(
                f"no {kind.upper()} training log (preset {kind}-id, or a log with {hold})"
            )
        chosen[kind] = pick
    coupled = [r for r in records if r.kind == "combined" and r.is_training]
    if len(coupled) > 1:
        raise ConfigError(
            f"more than one combined training log: {', '.join(r.source for r in coupled)}"
        )
    if coupled:
        chosen["combined"] = coupled[0]
    return chosen


def identify(
    records: list[Record], configs: dict[str, TrainConfig] | None = None, baselines: bool = True
) -> Identified:
    """Train on the training records, evaluate on all of them."""
    configs = configs or {kind: default_config(kind) for kind in ("mpc", "apc")}
    train = training_records(records)
    models: dict[str, dict[str, object]] = {}
    seconds: dict[str, float] = {}
    for kind in ("mpc", "apc"):
        rec, cfg = train[kind], configs[kind]
        u, y = rec.inputs(kind), rec.p_eff
        if cfg.output_limits is None:
            cfg = replace(cfg, output_limits=training_range(y))
        log.info(
            "training the %s RNN on %s (%d steps, %s)", kind.upper(), rec.name, rec.n, cfg.mode
        )
        t0, c0 = time.perf_counter(), time.process_time()
        rnn = train_narx(u, y, cfg, dt=rec.dt)
        seconds[kind] = time.perf_counter() - t0
        seconds[f"{kind}_cpu"] = time.process_time() - c0
        rnn.meta["trained_on"] = rec.name
        rnn.meta["prefilter"] = prefilter_header(
            rec.dt, rec.meta.get("cutoff_hz")
        )  # on duties and pressures
        found: dict[str, object] = {"rnn": rnn}
        if baselines:
            found["arx"] = fit_arx(
                u, y, cfg.na, cfg.nb, cfg.nk, dt=rec.dt, output_limits=cfg.output_limits
            )
            found["hammerstein"] = fit_hammerstein(
                u, y, cfg.na, cfg.nb, cfg.nk, dt=rec.dt, output_limits=cfg.output_limits
            )
            for family in ("arx", "hammerstein"):
                found[f"{family}_oe"] = refit_output_error(found[family], u, y)
            for family in FAMILIES[1:]:
                found[family].meta["trained_on"] = rec.name
        models[kind] = found
    coupled = None
    if "combined" in train:
        rec = train["combined"]
        cfg = configs.get("combined") or default_config(
            "combined", seed=configs["apc"].seed, progress=configs["apc"].progress
        )
        u, y = rec.inputs("combined"), rec.p_eff
        if cfg.output_limits is None:
            cfg = replace(cfg, output_limits=training_range(y))
        log.info("training the coupled RNN on %s (%d steps, %s)", rec.name, rec.n, cfg.mode)
        t0, c0 = time.perf_counter(), time.process_time()
        apc = models["apc"]["rnn"]
        warm = isinstance(apc, NarxModel) and min(cfg.hidden) >= apc.hidden
        coupled = train_narx(u, y, cfg, dt=rec.dt, init=apc_warm_start(apc) if warm else None)
        seconds["combined"] = time.perf_counter() - t0
        seconds["combined_cpu"] = time.process_time() - c0
        coupled.meta["trained_on"] = rec.name
        coupled.meta["prefilter"] = prefilter_header(rec.dt, rec.meta.get("cutoff_hz"))
    combined = {
        family: CombinedModel(
            models["mpc"][family],
            models["apc"][family],
            coupled=coupled if family == "rnn" else None,
        )
        for family in models["mpc"]
    }
    result = Identified(models, combined, {}, records, seconds)
    evaluate(result)
    return result


def model_for(result: Identified, record: Record, family: str):
    return (
        result.combined[family] if record.kind == "combined" else result.models[record.kind][family]
    )


def evaluate(result: Identified) -> None:
    """Fill ``result.metrics`` and ``result.predictions`` for every record, family and mode."""
    for rec in result.records:
        y = rec.p_eff
        per_model, preds = {}, {}
        for family in result.models["mpc"]:
            model = model_for(result, rec, family)
            u = rec.inputs()
            one = model.predict(u, y)
            free = model.simulate(u, y)
            start = model.n0
            per_model[family] = {
                "one_step": error_metrics(y, one, start),
                "free_run": error_metrics(y, free, start),
            }
            preds[family] = {"one_step": one, "free_run": free}
        name = rec.name
        if name in result.metrics:
            raise ConfigError(f"two logs give the data set name {name!r}: rename one")
        result.metrics[name] = per_model
        result.predictions[name] = preds
        rnn = result.combined["rnn"]
        if rnn.coupled is not None:
            u = rec.inputs("combined")
            if rec.kind == "combined":
                result.combined_metrics[name] = per_model["rnn"]
            else:
                result.combined_metrics[name] = {
                    "one_step": error_metrics(y, rnn.predict(u, y), rnn.n0),
                    "free_run": error_metrics(y, rnn.simulate(u, y), rnn.n0),
                }
            paper = rnn.min_rule
            one, free = paper.predict(u, y), paper.simulate(u, y)
            result.min_rule_metrics[name] = {
                "one_step": error_metrics(y, one, paper.n0),
                "free_run": error_metrics(y, free, paper.n0),
            }
            if rec.kind == "combined":  # the combined records' figures show it
                result.min_rule_predictions[name] = {"one_step": one, "free_run": free}


def save(result: Identified, models_dir: Path) -> list[Path]:
    """``mpc.npz``, ``apc.npz``, ``combined.npz`` (RNN) and ``baselines/*.npz``; metrics in each header."""
    models_dir = Path(models_dir)
    written = []
    for kind in ("mpc", "apc"):
        for family, model in result.models[kind].items():
            model.meta["metrics"] = {
                r.name: result.metrics[r.name][family] for r in result.records if r.kind == kind
            }
            model.meta["train_seconds"] = result.seconds.get(kind) if family == "rnn" else None
            path = models_dir / (
                f"{kind}.npz" if family == "rnn" else f"baselines/{kind}_{family}.npz"
            )
            written.append(save_model(model, path))
    rnn = result.combined["rnn"]
    rnn.meta["metrics"] = {
        r.name: result.metrics[r.name]["rnn"] for r in result.records if r.kind == "combined"
    }
    if rnn.coupled is not None:
        rnn.meta["structure"] = rnn.structure_name
        rnn.meta["combined_metrics"] = result.combined_metrics
        rnn.meta["min_rule_metrics"] = result.min_rule_metrics
        rnn.coupled.meta["train_seconds"] = result.seconds.get("combined")
    written.append(save_model(rnn, models_dir / "combined.npz"))
    return written


def simulate_campaign(
    seed: int = 0, noise: bool = True, presets=CAMPAIGN_ORDER, cutoff_hz: float | None = 10.0
) -> list[Record]:
    """The campaign's presets run offline through :func:`rig.plant.simulate` (experiment i: seed + i)."""
    from rig.plant import simulate
    from rig.profiles import PRESETS, build_profile

    records = []
    for i, name in enumerate(presets):
        profile = build_profile(name)
        sim = simulate(profile, seed=None if seed is None else seed + i, noise=noise)
        records.append(
            record_from_arrays(
                name,
                sim.pcsv_duty,
                sim.sol_duty,
                sim.p_eff,
                sim.p_line,
                kind=PRESETS[name].kind,
                cutoff_hz=cutoff_hz,
            )
        )
    return records
