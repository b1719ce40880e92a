"""``rig fleet``'s job: draw the units, run the tasks not yet done, write the table and report."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import pyarrow.parquet as pq

from rig.fleet.engine import RunStats, run_tasks
from rig.fleet.report import write_report
from rig.fleet.spec import FleetSpec
from rig.fleet.store import RESULTS, UNITS, RunDir
from rig.fleet.tasks import make_tasks, run_task, task_key

log = logging.getLogger(__name__)


@dataclass
class FleetResult:
    out_dir: Path
    tasks: int
    skipped: int
    stats: RunStats
    report: Path


def run_fleet(
    spec: FleetSpec,
    out_dir: Path,
    kind: str = "evaluate",
    workers: int | None = None,
    scheduler: str | None = None,
    resume: bool = False,
) -> FleetResult:
    """Run ``spec``'s ``kind`` tasks into ``out_dir``; with ``resume``, only those not done."""
    run_dir = RunDir(out_dir, spec, kind, resume)
    tasks = make_tasks(spec, kind)
    done = run_dir.done()
    todo = [t for t in tasks if task_key(t) not in done]
    log.info(
        "%d %s tasks (%d units x %d temperatures), %d done already",
        len(tasks),
        kind,
        spec.units,
        len(spec.oil_temps_c),
        len(tasks) - len(todo),
    )
    if not (Path(out_dir) / UNITS).exists():
        run_dir.write_units(spec)
    stats = run_tasks(
        todo,
        [task_key(t) for t in todo],
        run_task,
        run_dir.write_part,
        workers=workers,
        scheduler=scheduler,
        already_done=len(tasks) - len(todo),
    )
    results = run_dir.collect()
    units = pq.read_table(Path(out_dir) / UNITS)
    report = write_report(results, units, Path(out_dir), f"Fleet {kind}: {spec.source}")
    log.info("%s: %d rows; %s", Path(out_dir) / RESULTS, results.num_rows, report)
    return FleetResult(Path(out_dir), len(tasks), len(tasks) - len(todo), stats, report)
