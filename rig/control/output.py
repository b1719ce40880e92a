"""A run's result file: JSON (metadata, metrics and per-step arrays) or CSV (per-step columns).

The metadata is the sidecar's kind (:mod:`rig.logio.sidecar`): bus, CAN matrix and its
sha256, rig version, the models and the start time; a CSV result gets it as a sidecar
``RUN.csv.json``. Files are written to a temporary name and renamed, so an existing
result is never truncated before the new one is complete.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import time
from pathlib import Path
from typing import Any

import rig
from rig.control.loop import ControlRun
from rig.errors import ConfigError
from rig.logio.sidecar import write_sidecar

SUFFIXES = (".json", ".csv")


def check_output(path: Path) -> None:
    """Refuse an output whose suffix or directory is wrong, before the run starts."""
    if path.suffix.lower() not in SUFFIXES:
        raise ConfigError(f"{path}: the result must be {' or '.join(SUFFIXES)}")
    if not path.parent.is_dir():
        raise ConfigError(f"{path}: directory {path.parent} does not exist")


def run_meta(bus: str, models: Path, started: float) -> dict[str, Any]:
    """Sidecar-style metadata of a control run."""
    dbc = Path(rig.DBC_PATH)
    return {
        "tool": "rig control",
        "rig_version": rig.__version__,
        "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(started)),
        "bus": bus,
        "dbc": {"path": str(dbc), "sha256": hashlib.sha256(dbc.read_bytes()).hexdigest()},
        "models": str(models),
    }


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


def write_run(path: Path, run: ControlRun, metrics: dict[str, Any], meta: dict[str, Any]) -> Path:
    """Write ``run`` to ``path`` (``.json``: everything; ``.csv``: columns plus a sidecar)."""
    if path.suffix.lower() == ".json":
        doc = {**meta, **run.to_dict(arrays=True), "metrics": metrics}
        _atomic_write(path, json.dumps(doc, indent=1, sort_keys=True, default=float) + "\n")
        return path
    columns = run.columns()
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(list(columns))
    for row in zip(*columns.values(), strict=True):
        writer.writerow(["" if v != v else f"{float(v):.6g}" for v in row])
    _atomic_write(path, buffer.getvalue())
    write_sidecar(path, {**meta, **run.to_dict(arrays=False), "metrics": metrics})
    return path
