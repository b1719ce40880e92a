"""The work of one task: one plant unit at one oil temperature, every experiment, scored.

A task is a plain, JSON-serialisable dict (:func:`make_tasks`) and its result a list of
plain rows, one per experiment x model, so the same code runs serially, on the embedded
cluster, or on any Dask cluster whose workers can import :mod:`rig`.
"""

from __future__ import annotations

from typing import Any

from rig.fleet import identifier
from rig.fleet.spec import FleetSpec
from rig.plant import load_params, simulate
from rig.profiles import PRESETS, build_profile
from rig.suite.families import FAMILIES as SUITE_FAMILIES

TASK_KINDS = ("evaluate", "identify")
#: The columns of a result row, in table order.
KEY_COLUMNS = ("task", "unit", "oil_temp_c", "experiment", "kind", "model")
METRIC_COLUMNS = tuple(
    f"{mode}_{metric}" for mode in identifier.MODES for metric in identifier.METRIC_KEYS
)
#: ``identify`` tasks: the quality gate's verdict on the unit's networks, ``""`` if it passed
#: them all, else ``"kind: check"`` per refused one (``evaluate`` tasks: ``""``).
GATE_COLUMN = "gate"
COLUMNS = KEY_COLUMNS + METRIC_COLUMNS + (GATE_COLUMN,)

Task = dict[str, Any]
Row = dict[str, Any]


def task_key(task: Task) -> str:
    """A task's stable name: its file name in the run directory and its key on the cluster."""
    return f"{task['task']}-u{task['unit']:06d}-t{task['oil_temp_c']:+07.2f}"


def make_tasks(spec: FleetSpec, kind: str) -> list[Task]:
    """Every unit x temperature task of ``kind``, unit-major."""
    experiments = [{"name": e.name, "csv": e.csv} for e in spec.experiments]
    names = [e.name for e in spec.experiments]
    training = identifier.training_presets(spec.recipe)
    if kind == "identify":
        names = training + [n for n in names if n not in training]
    tasks = []
    for unit in range(spec.units):
        overrides = spec.unit_overrides(unit)
        for temp in spec.oil_temps_c:
            tasks.append(
                {
                    "task": kind,
                    "unit": unit,
                    "oil_temp_c": temp,
                    "overrides": overrides,
                    "experiments": experiments,
                    "noise": spec.noise,
                    "noise_seeds": {n: spec.noise_seed(unit, temp, n) for n in names},
                    "models": spec.models,
                    "families": list(spec.families),
                    "train_seed": spec.seed,
                    "recipe": spec.recipe,
                    "training": training,
                }
            )
    return tasks


def _profile(exp: dict):
    """A preset, a suite family (at its own held-out seed) or a CSV trajectory."""
    if exp["csv"] is not None:
        return build_profile("csv", file=exp["csv"])
    if exp["name"] in SUITE_FAMILIES:
        return SUITE_FAMILIES[exp["name"]].profile()
    return build_profile(exp["name"])


def _kind(name: str) -> str | None:
    if name in PRESETS:
        return PRESETS[name].kind
    if name in SUITE_FAMILIES:
        return str(SUITE_FAMILIES[name].kind)
    return None


def simulate_records(task: Task, names_and_csv: list[dict]) -> list[identifier.Record]:
    """Run the experiments on this task's unit, offline (``rig.plant``, no bus)."""
    params = load_params(overrides=task["overrides"])
    records = []
    for exp in names_and_csv:
        profile = _profile(exp)
        sim = simulate(
            profile,
            params=params,
            oil_temp_c=task["oil_temp_c"],
            seed=task["noise_seeds"][exp["name"]],
            noise=task["noise"],
        )
        records.append(
            identifier.make_record(
                exp["name"],
                sim.pcsv_duty,
                sim.sol_duty,
                sim.p_eff,
                sim.p_line,
                kind=_kind(exp["name"]),
            )
        )
    return records


def _row(task: Task, record, model: str, metrics: identifier.Evaluation, gate: str = "") -> Row:
    row: Row = {
        "task": task["task"],
        "unit": task["unit"],
        "oil_temp_c": task["oil_temp_c"],
        "experiment": record.name,
        "kind": str(record.kind),
        "model": model,
    }
    for mode in identifier.MODES:
        for key in identifier.METRIC_KEYS:
            row[f"{mode}_{key}"] = float(metrics[mode][key])
    row[GATE_COLUMN] = gate
    return row


def evaluate(task: Task) -> list[Row]:
    """Score the given models on this unit's experiments: one row per experiment x family."""
    records = simulate_records(task, task["experiments"])
    rows = []
    for family in task["families"]:
        models = identifier.load_models(task["models"], family)
        for rec in records:
            rows.append(_row(task, rec, family, identifier.score(models[str(rec.kind)], rec)))
    return rows


def identify(task: Task) -> list[Row]:
    """Identify this unit from scratch (the recipe's training presets), score it on its own
    experiments; every row carries the quality gate's verdict."""
    train = [{"name": n, "csv": None} for n in task["training"]]
    wanted = [e for e in task["experiments"] if e["name"] not in task["training"]]
    records = simulate_records(task, train + wanted)
    baselines = any(f != "rnn" for f in task["families"])
    metrics, gate = identifier.identify_unit(records, task["train_seed"], baselines, task["recipe"])
    rows = []
    for family in task["families"]:
        for rec in records[len(train) :]:
            rows.append(_row(task, rec, family, metrics[rec.name][family], gate))
    return rows


def run_task(task: Task) -> list[Row]:
    """Run one task of either kind."""
    return evaluate(task) if task["task"] == "evaluate" else identify(task)
