"""A fleet run's directory: one Parquet part per finished task, then the sorted result table.

Layout of ``DIR``:

- ``run.json``: the task kind and the fleet file (its text and sha256) the run belongs to;
- ``parts/TASK.parquet``: the rows of one finished task, written atomically (temporary
  file, fsync, rename), so an interrupted run keeps every finished task and loses none;
- ``units.parquet``: every unit's drawn parameter values;
- ``results.parquet``: all rows sorted by task, unit, temperature, experiment and model,
  the same bytes for the same fleet file and seed however the tasks were scheduled.

A directory that holds a run is continued only with ``resume=True`` and only for the same
fleet file and task kind; nothing recorded there is ever overwritten.
"""

from __future__ import annotations

import hashlib
import json
import os
import stat
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from rig.errors import ConfigError
from rig.fleet.spec import FleetSpec
from rig.fleet.tasks import GATE_COLUMN, KEY_COLUMNS, METRIC_COLUMNS, Row

RUN_FILE = "run.json"
PARTS = "parts"
RESULTS = "results.parquet"
UNITS = "units.parquet"
SCHEMA = pa.schema(
    [
        ("task", pa.string()),
        ("unit", pa.int64()),
        ("oil_temp_c", pa.float64()),
        ("experiment", pa.string()),
        ("kind", pa.string()),
        ("model", pa.string()),
        *((c, pa.float64()) for c in METRIC_COLUMNS),
        (GATE_COLUMN, pa.string()),
    ]
)


def _write_atomic(table: pa.Table, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    pq.write_table(table, tmp, compression="zstd", write_statistics=False)
    with open(tmp, "rb") as handle:
        os.fsync(handle.fileno())
    os.replace(tmp, path)


def _check_dir(path: Path) -> None:
    """Our own real directory, not a symlink, not writable by others."""
    info = path.lstat()
    if stat.S_ISLNK(info.st_mode) or not stat.S_ISDIR(info.st_mode):
        raise ConfigError(f"{path}: not a directory (symlinks are not followed)")
    if info.st_uid != os.getuid():
        raise ConfigError(f"{path}: owned by another user")
    if info.st_mode & stat.S_IWOTH:
        raise ConfigError(f"{path}: writable by every user")


class RunDir:
    """The output directory of one ``rig fleet`` run."""

    def __init__(self, path: str | Path, spec: FleetSpec, kind: str, resume: bool) -> None:
        self.path = Path(path)
        self.parts = self.path / PARTS
        digest = hashlib.sha256(spec.text.encode()).hexdigest()
        header = {"task": kind, "fleet_sha256": digest, "fleet": spec.text, "source": spec.source}
        run_file = self.path / RUN_FILE
        if self.path.exists() or self.path.is_symlink():
            _check_dir(self.path)
        if run_file.exists():
            if not resume:
                raise ConfigError(
                    f"{self.path}: holds a fleet run already: --resume continues it, or choose "
                    "another -o"
                )
            try:
                old = json.loads(run_file.read_text())
            except (OSError, ValueError) as exc:
                raise ConfigError(f"{run_file}: unreadable ({exc})") from None
            if old.get("fleet_sha256") != digest or old.get("task") != kind:
                raise ConfigError(
                    f"{run_file}: the run there is of another fleet file or task "
                    f"({old.get('task')!r}); --resume continues only the same run"
                )
        else:
            if self.path.exists() and any(self.path.iterdir()):
                raise ConfigError(
                    f"{self.path}: not empty and holds no fleet run: choose another -o"
                )
            self.path.mkdir(parents=True, exist_ok=True)
            tmp = run_file.with_name(f".{RUN_FILE}.tmp")
            tmp.write_text(json.dumps(header, indent=2, sort_keys=True) + "\n")
            os.replace(tmp, run_file)
        self.parts.mkdir(exist_ok=True)
        _check_dir(self.parts)

    def done(self) -> set[str]:
        """Keys of the tasks whose rows are safely on disk."""
        return {p.stem for p in self.parts.glob("*.parquet")}

    def write_part(self, key: str, rows: list[Row]) -> None:
        table = pa.Table.from_pylist(rows, schema=SCHEMA)
        _write_atomic(table, self.parts / f"{key}.parquet")

    def write_units(self, spec: FleetSpec) -> Path:
        keys = [v.key for v in spec.variations]
        columns: dict[str, list] = {"unit": list(range(spec.units))}
        draws = [spec.unit_overrides(u) for u in range(spec.units)]
        for key in keys:
            columns[key] = [d[key] for d in draws]
        schema = pa.schema([("unit", pa.int64()), *((k, pa.float64()) for k in keys)])
        path = self.path / UNITS
        _write_atomic(pa.Table.from_pydict(columns, schema=schema), path)
        return path

    def collect(self) -> pa.Table:
        """Every part's rows, sorted by the key columns, written as ``results.parquet``."""
        files = sorted(self.parts.glob("*.parquet"))
        tables = [pq.read_table(f, schema=SCHEMA) for f in files]
        table = pa.concat_tables(tables) if tables else SCHEMA.empty_table()
        table = table.sort_by([(c, "ascending") for c in KEY_COLUMNS])
        _write_atomic(table, self.path / RESULTS)
        return table
