"""Saving a campaign's models: every file staged, then moved into the models directory together.

Files are written into a temporary directory beside the models directory and moved in
(each by an atomic rename) only once every one of them is written, so an error while
writing leaves the models directory as it was.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from rig.errors import ConfigError
from rig.ident.acceptance import gate_error
from rig.ident.evaluation import Identified
from rig.ident.metrics import Metrics
from rig.ident.modelfile import Rejection, save_model
from rig.vocab import ModelKind, RecordKind


@contextmanager
def staged(models_dir: Path) -> Iterator[Path]:
    """A temporary directory whose files move into ``models_dir`` when the block ends normally.

    Relative paths are kept (``baselines/x.npz`` lands in ``models_dir/baselines/``); on an
    exception nothing moves and the temporary directory is removed.
    """
    models_dir = Path(models_dir)
    parent = models_dir.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=f".{models_dir.name}.", dir=parent))
    except OSError as exc:
        raise ConfigError(f"{models_dir}: cannot write models: {exc.strerror}") from None
    try:
        yield stage
        files = sorted(p for p in stage.rglob("*") if p.is_file())
        if models_dir.exists() and not models_dir.is_dir():
            raise ConfigError(f"{models_dir}: not a directory")
        for path in files:
            target = models_dir / path.relative_to(stage)
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(path, target)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def save(result: Identified, models_dir: Path, keep_rejects: bool = False) -> list[Path]:
    """``mpc.npz``, ``apc.npz``, ``combined.npz`` (RNN) and ``baselines/*.npz``, metrics in each
    header.

    When an RNN is in ``result.rejected``, nothing is written and ``QualityGateError``
    names it, unless ``keep_rejects``: then it is marked ``"rejected": {"check", "reason"}`` in
    its header (the combined model when its coupled part, its MPC or its APC part is).
    """
    if result.rejected and not keep_rejects:
        raise gate_error(result.rejected, kept=False)
    models_dir = Path(models_dir)
    written = []
    with staged(models_dir) as stage:
        for kind in (ModelKind.MPC, ModelKind.APC):
            for family, model in result.models[kind].items():
                model.meta["metrics"] = {
                    r.name: result.metrics[r.name][family].as_dict()
                    for r in result.records
                    if r.kind == kind
                }
                model.meta["train_seconds"] = result.seconds.get(kind) if family == "rnn" else None
                name = f"{kind}.npz" if family == "rnn" else f"baselines/{kind}_{family}.npz"
                mark = result.rejected.get(kind) if family == "rnn" else None
                save_model(model, stage / name, rejected=mark)
                written.append(models_dir / name)
        rnn = result.combined["rnn"]
        rnn.meta["metrics"] = {
            r.name: result.metrics[r.name]["rnn"].as_dict()
            for r in result.records
            if r.kind == RecordKind.COMBINED
        }
        if rnn.coupled is not None:
            rnn.meta["structure"] = rnn.structure_name
            rnn.meta["combined_metrics"] = {
                k: ev.as_dict() for k, ev in result.combined_metrics.items()
            }
            rnn.meta["min_rule_metrics"] = {
                k: ev.as_dict() for k, ev in result.min_rule_metrics.items()
            }
            rnn.coupled.meta["train_seconds"] = result.seconds.get(ModelKind.COMBINED)
        parts = (ModelKind.COMBINED, ModelKind.MPC, ModelKind.APC)
        mark = next((result.rejected[k] for k in parts if k in result.rejected), None)
        save_model(rnn, stage / "combined.npz", rejected=mark)
        written.append(models_dir / "combined.npz")
    return written


def save_table_models(
    models: dict,
    metrics: Metrics,
    models_dir: Path,
    rejected: Rejection | None = None,
    keep_rejects: bool = False,
) -> list[Path]:
    """A table's models (``rig identify --csv``): ``model.npz`` (RNN) and ``<family>.npz``.

    A ``rejected`` RNN stops the save (``QualityGateError``) unless ``keep_rejects``; then it
    is marked ``"rejected"`` in its header.
    """
    if rejected is not None and not keep_rejects:
        raise gate_error({"rnn": rejected}, kept=False)
    models_dir = Path(models_dir)
    written = []
    with staged(models_dir) as stage:
        for family, model in models.items():
            model.meta["metrics"] = {name: metrics[name][family].as_dict() for name in metrics}
            name = "model.npz" if family == "rnn" else f"{family}.npz"
            save_model(model, stage / name, rejected=rejected if family == "rnn" else None)
            written.append(models_dir / name)
    return written
