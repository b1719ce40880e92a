"""Evaluation: every model of a campaign on every record, one step ahead and in free run.

Every record, training ones included, is evaluated for every family. When the combined RNN
has a coupled part, it and the paper's Fig. 6 min-rule of its MPC and APC parts are also
evaluated on every record, inputs PCSV and SOL duty (the observer runs the combined model on
every experiment).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from rig.errors import ConfigError
from rig.ident.combined import CombinedModel
from rig.ident.dataset import Record
from rig.ident.metrics import ErrorMetrics, Evaluation, Metrics
from rig.vocab import ModelKind, RecordKind

if TYPE_CHECKING:
    from rig.ident.modelfile import Rejection

#: ``arx`` and ``hammerstein`` by least squares, ``*_oe`` refitted on free-run error.
FAMILIES = ("rnn", "arx", "hammerstein", "arx_oe", "hammerstein_oe")
#: A model's predictions on one record: ``{mode: series}``.
Predictions = dict[str, np.ndarray]


@dataclass
class Identified:
    """Everything one campaign produced."""

    models: dict[str, dict[str, Any]]  # kind -> family -> model
    combined: dict[str, CombinedModel]  # family -> combined model
    metrics: Metrics
    records: list[Record]
    seconds: dict[str, float] = field(default_factory=dict)
    predictions: dict[str, dict[str, Predictions]] = field(default_factory=dict)
    #: When the combined RNN has a coupled part: the combined RNN (what the observer runs) and the
    #: paper's Fig. 6 min-rule of its MPC and APC parts on every record, ``{dataset: Evaluation}``;
    #: and the min-rule's predictions on the combined records.
    combined_metrics: dict[str, Evaluation] = field(default_factory=dict)
    min_rule_metrics: dict[str, Evaluation] = field(default_factory=dict)
    min_rule_predictions: dict[str, Predictions] = field(default_factory=dict)
    #: The RNNs that failed an acceptance check, ``{kind: Rejection}`` (:mod:`rig.ident.acceptance`;
    #: kind ``combined`` is the coupled part).
    rejected: dict[str, Rejection] = field(default_factory=dict)


def evaluate_model(model, u: np.ndarray, y: np.ndarray) -> tuple[Evaluation, Predictions]:
    """``model`` on inputs ``u`` against ``y``, from its first predicted step (``model.n0``)."""
    one, free = model.predict(u, y), model.simulate(u, y)
    evaluation = Evaluation(
        one_step=ErrorMetrics.of(y, one, model.n0), free_run=ErrorMetrics.of(y, free, model.n0)
    )
    return evaluation, {"one_step": one, "free_run": free}


def model_for(result: Identified, record: Record, family: str):
    """The model of ``family`` that predicts ``record``: its kind's, or the combined one."""
    if record.kind == RecordKind.COMBINED:
        return result.combined[family]
    return result.models[record.kind][family]


def evaluate(result: Identified) -> None:
    """Fill ``result.metrics`` and ``result.predictions`` for every record, family and mode."""
    for rec in result.records:
        y = rec.p_eff
        per_model: dict[str, Evaluation] = {}
        preds: dict[str, Predictions] = {}
        for family in result.models[ModelKind.MPC]:
            per_model[family], preds[family] = evaluate_model(
                model_for(result, rec, family), rec.inputs(), y
            )
        name = rec.name
        if name in result.metrics:
            raise ConfigError(f"two logs give the data set name {name!r}: rename one")
        result.metrics[name] = per_model
        result.predictions[name] = preds
        rnn = result.combined["rnn"]
        if rnn.coupled is not None:
            u = rec.inputs(ModelKind.COMBINED)
            if rec.kind == RecordKind.COMBINED:
                result.combined_metrics[name] = per_model["rnn"]
            else:
                result.combined_metrics[name] = evaluate_model(rnn, u, y)[0]
            result.min_rule_metrics[name], paper = evaluate_model(rnn.min_rule, u, y)
            if rec.kind == RecordKind.COMBINED:  # the combined records' figures show it
                result.min_rule_predictions[name] = paper
