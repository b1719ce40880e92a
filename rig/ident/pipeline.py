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
from rig.ident.acceptance import check_network, check_segments, gate_error
from rig.ident.baselines import fit_arx, fit_hammerstein, refit_output_error
from rig.ident.combined import CombinedModel
from rig.ident.dataset import Record
from rig.ident.delays import DelayModel
from rig.ident.evaluation import FAMILIES, Identified, evaluate, evaluate_model, model_for
from rig.ident.filtering import prefilter_header
from rig.ident.metrics import MODES, Metrics
from rig.ident.modelfile import Rejection
from rig.ident.narx import NarxModel
from rig.ident.persistence import save
from rig.ident.recipe import LIMIT_MARGIN, default_config
from rig.ident.simulation import simulate_campaign
from rig.ident.train import NARX, TrainConfig, train_segments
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
    "trained_on",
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


def training_records(
    records: list[Record], configs: dict[str, TrainConfig] | None = None
) -> dict[str, list[Record]]:
    """The MPC and APC training records, and the coupled model's (key ``combined``) if any.

    Each kind trains on the records named as its training sets, as one training problem with
    no joins between them (:func:`rig.ident.train.train_narx_segments`): those of
    ``configs[kind].training_sets`` (also at several oil temperatures, ``@<T>C``, or runs of
    one log, ``#k``), or without that list every record named ``*-id`` of the kind; for logs
    without presets, the first record of the kind. A clear error if the MPC or APC record is
    missing, or if named training records lack a set the recipe trains on. The coupled model
    trains only on records named as training sets, never on a combined validation.
    """
    configs = configs or {}
    chosen: dict[str, list[Record]] = {}
    for kind in (RecordKind.MPC, RecordKind.APC, RecordKind.COMBINED):
        of_kind = [r for r in records if r.kind == kind]
        named = [r for r in of_kind if r.is_training]
        cfg = configs.get(kind)
        wanted = cfg.training_sets if cfg is not None else ()
        if named and wanted:
            missing = [w for w in wanted if not any(r.preset == w for r in named)]
            if missing:
                have = ", ".join(sorted({r.preset for r in named}))
                raise ConfigError(
                    f"the {kind.upper()} network trains on {', '.join(wanted)}, and the logs "
                    f"have no {', '.join(missing)} (training logs: {have}); record it with "
                    f"rig campaign --presets {' '.join(missing)}, or choose --recipe paper"
                )
            named = [r for r in named if r.preset in wanted]
        if kind == RecordKind.COMBINED:
            if named:
                chosen[kind] = named
            continue
        pick = named or of_kind[:1]
        if not pick:
            hold = (
                f"SOL at {SOL_HOLD:g} %" if kind == RecordKind.MPC else f"PCSV at {PCSV_HOLD:g} %"
            )
            raise ConfigError(
                f"no {kind.upper()} training log (preset {kind}-id, or a log with {hold})"
            )
        chosen[kind] = pick
    return chosen


def trained_on(records: list[Record]) -> dict[str, Any]:
    """The header fields naming a model's training records and their oil temperatures (deg C)."""
    temps = sorted({float(r.meta["oil_temp_c"]) for r in records if "oil_temp_c" in r.meta})
    fields: dict[str, Any] = {"trained_on": ", ".join(r.name for r in records)}
    if temps:
        fields["oil_temps_c"] = temps
    return fields


def _segments(records: list[Record], kind: str) -> list[tuple[np.ndarray, np.ndarray]]:
    return [(r.inputs(kind), r.p_eff) for r in records]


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
    train = training_records(records, configs)
    models: dict[str, dict[str, Any]] = {}
    seconds: dict[str, float] = {}
    rejected: dict[str, Rejection] = {}
    for kind in (RecordKind.MPC, RecordKind.APC):
        recs, cfg = train[kind], configs[kind]
        segments = _segments(recs, kind)
        y_all = np.concatenate([y for _, y in segments])
        if cfg.output_limits is None:
            cfg = replace(cfg, output_limits=training_range(y_all))
        log.info(
            "training the %s RNN on %s (%d steps, %s)",
            kind.upper(),
            ", ".join(r.name for r in recs),
            len(y_all),
            cfg.mode,
        )
        t0, c0 = time.perf_counter(), time.process_time()
        rnn = train_segments(segments, cfg, dt=recs[0].dt)
        seconds[kind] = time.perf_counter() - t0
        seconds[f"{kind}_cpu"] = time.process_time() - c0
        # the low-pass the training data passed, on duties and pressures
        rnn.meta["prefilter"] = prefilter_header(recs[0].dt, recs[0].meta.get("cutoff_hz"))
        rejection = check_segments(rnn, segments, cfg.val_fraction, unique=cfg.unique_steady_state)
        if rejection is not None:
            rejected[kind] = rejection
        found: dict[str, Any] = {"rnn": rnn}
        if baselines:  # least squares has no segments: the first training record
            found.update(fit_baselines(*segments[0], cfg, recs[0].dt))
        for family, model in found.items():
            model.meta.update(trained_on(recs if family == "rnn" else recs[:1]))
        models[kind] = found
    coupled: DelayModel | None = None
    if RecordKind.COMBINED in train:
        recs = train[RecordKind.COMBINED]
        apc_cfg = configs[RecordKind.APC]
        cfg = configs.get(RecordKind.COMBINED) or default_config(
            RecordKind.COMBINED,
            seed=apc_cfg.seed,
            progress=apc_cfg.progress,
            model_class=apc_cfg.model_class,
        )
        segments = _segments(recs, RecordKind.COMBINED)
        y_all = np.concatenate([y for _, y in segments])
        if cfg.output_limits is None:
            cfg = replace(cfg, output_limits=training_range(y_all))
        log.info(
            "training the coupled RNN on %s (%d steps, %s)",
            ", ".join(r.name for r in recs),
            len(y_all),
            cfg.mode,
        )
        t0, c0 = time.perf_counter(), time.process_time()
        apc = models[RecordKind.APC]["rnn"]
        # The warm start widens the APC network's input layer: NARX into NARX only; a state
        # model's coupled part trains from its own random starts.
        warm = (
            cfg.model_class == NARX and isinstance(apc, NarxModel) and min(cfg.hidden) >= apc.hidden
        )
        coupled = train_segments(
            segments, cfg, dt=recs[0].dt, init=apc_warm_start(apc) if warm else None
        )
        seconds[RecordKind.COMBINED] = time.perf_counter() - t0
        seconds[f"{RecordKind.COMBINED}_cpu"] = time.process_time() - c0
        coupled.meta.update(trained_on(recs))
        rejection = check_segments(
            coupled, segments, cfg.val_fraction, unique=cfg.unique_steady_state
        )
        if rejection is not None:
            rejected[RecordKind.COMBINED] = rejection
        coupled.meta["prefilter"] = prefilter_header(recs[0].dt, recs[0].meta.get("cutoff_hz"))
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
    models: dict[str, Any] = {"rnn": train_segments([(u, y)], cfg, dt=dt)}
    rejected = check_network(models["rnn"], u, y, cfg.val_fraction)
    if baselines:
        models.update(fit_baselines(u, y, cfg, dt))
    metrics: Metrics = {
        name: {family: evaluate_model(model, su, sy)[0] for family, model in models.items()}
        for name, (su, sy) in sets.items()
    }
    return TableIdentified(models, metrics, rejected)
