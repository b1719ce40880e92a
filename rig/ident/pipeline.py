"""Identification orchestration: choose the training records, train every family, evaluate.

Training records are the ``mpc-id`` and ``apc-id`` experiments (or, for logs without
presets, the first record of each kind), and, when present, the ``combined-id``
experiment for the coupled part of the combined RNN model (never a validation record).
A plain table (``rig identify --csv``) goes through the same training and evaluation
(:func:`identify_table`). The recipe's settings are in :mod:`rig.ident.recipe`,
evaluation in :mod:`rig.ident.evaluation`, saving in :mod:`rig.ident.persistence`,
the offline campaign in :mod:`rig.ident.simulation`.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from rig.errors import ConfigError
from rig.ident.acceptance import check_network, gate_error
from rig.ident.baselines import fit_arx, fit_hammerstein, refit_output_error
from rig.ident.combined import CombinedModel
from rig.ident.dataset import Record
from rig.ident.evaluation import FAMILIES, Identified, evaluate, evaluate_model, model_for
from rig.ident.filtering import prefilter_header
from rig.ident.metrics import MODES, Metrics
from rig.ident.modelfile import Rejection
from rig.ident.narx import NarxModel
from rig.ident.persistence import save
from rig.ident.recipe import LIMIT_MARGIN, default_config
from rig.ident.simulation import simulate_campaign
from rig.ident.train import TrainConfig, train_narx
from rig.ident.warmstart import apc_warm_start
from rig.profiles.presets import PCSV_HOLD, SOL_HOLD
from rig.vocab import CAMPAIGN_ORDER, PAPER_ORDER, PresetName, RecordKind

# Names other packages import from here (kept while they move to the modules above).
__all__ = [
    "CAMPAIGN_ORDER",
    "FAMILIES",
    "MODES",
    "PAPER_ORDER",
    "Identified",
    "TableIdentified",
    "apc_warm_start",
    "default_config",
    "evaluate",
    "fit_baselines",
    "gate_error",
    "identify",
    "identify_table",
    "model_for",
    "save",
    "simulate_campaign",
    "training_range",
    "training_records",
]

log = logging.getLogger(__name__)

#: The coupled combined model's training preset (both duties varying), beyond the paper.
COUPLED_TRAINING = PresetName.COMBINED_ID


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
    for kind in (RecordKind.MPC, RecordKind.APC):
        of_kind = [r for r in records if r.kind == kind]
        named = [r for r in of_kind if r.is_training]
        if len(named) > 1:
            raise ConfigError(
                f"more than one {kind.upper()} training log: {', '.join(r.source for r in named)}"
            )
        pick = named[0] if named else (of_kind[0] if of_kind else None)
        if pick is None:
            hold = (
                f"SOL at {SOL_HOLD:g} %" if kind == RecordKind.MPC else f"PCSV at {PCSV_HOLD:g} %"
            )
            raise ConfigError(
                f"no {kind.upper()} training log (preset {kind}-id, or a log with {hold})"
            )
        chosen[kind] = pick
    coupled = [r for r in records if r.kind == RecordKind.COMBINED and r.is_training]
    if len(coupled) > 1:
        raise ConfigError(
            f"more than one combined training log: {', '.join(r.source for r in coupled)}"
        )
    if coupled:
        chosen[RecordKind.COMBINED] = coupled[0]
    return chosen


def fit_baselines(u: np.ndarray, y: np.ndarray, cfg: TrainConfig, dt: float) -> dict[str, Any]:
    """ARX and Hammerstein by least squares, and both refitted on free-run error (``*_oe``)."""
    limits = cfg.output_limits
    found: dict[str, Any] = {
        "arx": fit_arx(u, y, cfg.na, cfg.nb, cfg.nk, dt=dt, output_limits=limits),
        "hammerstein": fit_hammerstein(u, y, cfg.na, cfg.nb, cfg.nk, dt=dt, output_limits=limits),
    }
    for family in ("arx", "hammerstein"):
        found[f"{family}_oe"] = refit_output_error(found[family], u, y)
    return found


def identify(
    records: list[Record], configs: dict[str, TrainConfig] | None = None, baselines: bool = True
) -> Identified:
    """Train on the training records, evaluate on all of them."""
    configs = configs or {kind: default_config(kind) for kind in (RecordKind.MPC, RecordKind.APC)}
    train = training_records(records)
    models: dict[str, dict[str, Any]] = {}
    seconds: dict[str, float] = {}
    rejected: dict[str, Rejection] = {}
    for kind in (RecordKind.MPC, RecordKind.APC):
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
        # the low-pass the training data passed, on duties and pressures
        rnn.meta["prefilter"] = prefilter_header(rec.dt, rec.meta.get("cutoff_hz"))
        rejection = check_network(rnn, u, y, cfg.val_fraction)
        if rejection is not None:
            rejected[kind] = rejection
        found: dict[str, Any] = {"rnn": rnn}
        if baselines:
            found.update(fit_baselines(u, y, cfg, rec.dt))
        for model in found.values():
            model.meta["trained_on"] = rec.name
        models[kind] = found
    coupled = None
    if RecordKind.COMBINED in train:
        rec = train[RecordKind.COMBINED]
        apc_cfg = configs[RecordKind.APC]
        cfg = configs.get(RecordKind.COMBINED) or default_config(
            RecordKind.COMBINED, seed=apc_cfg.seed, progress=apc_cfg.progress
        )
        u, y = rec.inputs(RecordKind.COMBINED), rec.p_eff
        if cfg.output_limits is None:
            cfg = replace(cfg, output_limits=training_range(y))
        log.info("training the coupled RNN on %s (%d steps, %s)", rec.name, rec.n, cfg.mode)
        t0, c0 = time.perf_counter(), time.process_time()
        apc = models[RecordKind.APC]["rnn"]
        warm = isinstance(apc, NarxModel) and min(cfg.hidden) >= apc.hidden
        coupled = train_narx(u, y, cfg, dt=rec.dt, init=apc_warm_start(apc) if warm else None)
        seconds[RecordKind.COMBINED] = time.perf_counter() - t0
        seconds[f"{RecordKind.COMBINED}_cpu"] = time.process_time() - c0
        coupled.meta["trained_on"] = rec.name
        rejection = check_network(coupled, u, y, cfg.val_fraction)
        if rejection is not None:
            rejected[RecordKind.COMBINED] = rejection
        coupled.meta["prefilter"] = prefilter_header(rec.dt, rec.meta.get("cutoff_hz"))
    combined = {
        family: CombinedModel(
            models[RecordKind.MPC][family],
            models[RecordKind.APC][family],
            coupled=coupled if family == "rnn" else None,
        )
        for family in models[RecordKind.MPC]
    }
    result = Identified(models, combined, {}, records, seconds, rejected=rejected)
    evaluate(result)
    return result


@dataclass
class TableIdentified:
    """One NARX (``rnn``) and its baselines trained on a plain table, evaluated on each set."""

    models: dict[str, Any]  # family -> model
    metrics: Metrics  # set name -> family -> Evaluation
    #: The RNN's failed acceptance check, if it failed one (:mod:`rig.ident.acceptance`).
    rejected: Rejection | None = None


def identify_table(
    sets: dict[str, tuple[np.ndarray, np.ndarray]],
    cfg: TrainConfig,
    dt: float,
    *,
    baselines: bool = True,
    train_set: str = "train",
) -> TableIdentified:
    """Train on ``sets[train_set]`` (inputs (N, n_u), output (N,)), evaluate on every set."""
    u, y = sets[train_set]
    models: dict[str, Any] = {"rnn": train_narx(u, y, cfg, dt=dt)}
    rejected = check_network(models["rnn"], u, y, cfg.val_fraction)
    if baselines:
        models.update(fit_baselines(u, y, cfg, dt))
    metrics: Metrics = {
        name: {family: evaluate_model(model, su, sy)[0] for family, model in models.items()}
        for name, (su, sy) in sets.items()
    }
    return TableIdentified(models, metrics, rejected)
