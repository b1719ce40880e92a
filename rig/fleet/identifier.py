"""The fleet's only contact with the identifier (:mod:`rig.ident`): records, scoring, training.

Every call into the identification pipeline's API goes through this module, so a
restructured :mod:`rig.ident` needs changes here only. Nothing here computes a metric
or loads a model file itself: it calls the identifier's functions.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from rig.errors import ModelFileError
from rig.ident.combined import CombinedModel
from rig.ident.dataset import Record, record_from_arrays
from rig.ident.evaluation import evaluate_model
from rig.ident.metrics import METRIC_KEYS, MODES, Evaluation
from rig.ident.modelfile import load_model
from rig.observer.models import load_observer_model
from rig.vocab import ModelKind, RecordKind

__all__ = [
    "METRIC_KEYS",
    "MODES",
    "Evaluation",
    "Record",
    "identify_unit",
    "load_models",
    "make_record",
    "score",
    "training_presets",
]


def _configs(recipe: str, seed: int) -> dict:
    from rig.ident.recipe import default_config

    return {
        kind: default_config(kind, recipe=recipe, seed=seed, progress=False) for kind in ModelKind
    }


def training_presets(recipe: str) -> list[str]:
    """What identification from scratch with ``recipe`` trains on, every model kind's sets."""
    configs = _configs(recipe, 0)
    return list(dict.fromkeys(name for kind in ModelKind for name in configs[kind].training_sets))


def make_record(name: str, pcsv, sol, p_eff, p_line, kind: str | None) -> Record:
    """A record as the identifier builds one from a simulation (10 Hz zero-phase low-pass)."""
    return record_from_arrays(name, pcsv, sol, p_eff, p_line, kind=kind)


def score(model, record: Record) -> Evaluation:
    """One-step and free-run metrics of ``model`` on ``record``, as the identifier evaluates."""
    evaluation, _ = evaluate_model(model, record.inputs(), record.p_eff)
    return evaluation


@lru_cache(maxsize=8)
def _load(models_dir: str, family: str, stamp: tuple) -> dict[str, object]:
    root = Path(models_dir)
    if family == "rnn":
        combined = load_observer_model(root)
        parts = {}
        for kind in (ModelKind.MPC, ModelKind.APC):
            path = root / f"{kind.value}.npz"
            parts[kind.value] = (
                load_model(path) if path.is_file() else getattr(combined, kind.value)
            )
        return {**parts, RecordKind.COMBINED.value: combined}
    mpc, apc = (load_model(root / "baselines" / f"{k}_{family}.npz") for k in ("mpc", "apc"))
    if isinstance(mpc, CombinedModel) or isinstance(apc, CombinedModel):
        raise ModelFileError(f"{root}/baselines: a combined model where an MPC/APC one belongs")
    return {"mpc": mpc, "apc": apc, RecordKind.COMBINED.value: CombinedModel(mpc, apc)}


def load_models(models_dir: str, family: str) -> dict[str, object]:
    """``{record kind: model}`` of one family from a models directory, as the identifier
    evaluates them: the MPC and APC models on their records, the combined one on combined
    records. Cached per process; a changed file is read again."""
    root = Path(models_dir)
    if not root.is_dir():
        raise ModelFileError(f"{root}: not a models directory")
    stamp = tuple(
        (str(p), p.stat().st_mtime_ns) for p in sorted(root.rglob("*.npz")) if p.is_file()
    )
    return _load(str(root), family, stamp)


def identify_unit(
    records: list[Record], seed: int, baselines: bool, recipe: str
) -> tuple[dict[str, dict], str]:
    """Identify one unit from scratch with ``recipe`` at training seed ``seed``.

    Returns ``{record name: {family: Evaluation}}`` on every record, and the quality gate's
    verdict: ``""`` when every network passed, else ``"kind: check"`` for each refused one.
    """
    from rig.ident.pipeline import identify  # torch: only when training

    result = identify(records, _configs(recipe, seed), baselines=baselines)
    verdict = ", ".join(f"{kind}: {r.check}" for kind, r in sorted(result.rejected.items()))
    return result.metrics, verdict
