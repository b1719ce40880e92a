"""Running fleet tasks on Dask.distributed: an embedded loopback cluster, or an existing one.

The embedded cluster (:func:`local_cluster`) is one worker process per core, one
thread each, bound to 127.0.0.1, no dashboard: nothing to set up. ``scheduler`` (an
address such as ``tcp://10.0.0.5:8786``) runs the same tasks on an existing cluster
whose workers can import :mod:`rig`. The scheduler re-runs a task whose worker died
(the nanny starts a new worker), and a task that raised is retried ``retries`` times.
Every finished task's rows are handed to ``on_done`` as they arrive, so the caller
writes them at once. ``workers=0`` runs the same tasks serially in this process.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from tqdm import tqdm

from rig.errors import ExperimentError

log = logging.getLogger(__name__)

#: A task that raised is tried this many times more (a worker's death is handled apart).
RETRIES = 2


@dataclass
class RunStats:
    """What one run did: tasks run, seconds of wall time, and failures by task key."""

    ran: int = 0
    seconds: float = 0.0
    failed: dict[str, str] = field(default_factory=dict)


def default_workers() -> int:
    return max(1, len(os.sched_getaffinity(0)))


def local_cluster(workers: int):
    """An embedded cluster: ``workers`` processes with one thread each, loopback only."""
    from distributed import LocalCluster

    if logging.getLogger().getEffectiveLevel() > logging.DEBUG:  # its INFO lines are chatter
        logging.getLogger("distributed").setLevel(logging.WARNING)
    return LocalCluster(
        n_workers=workers,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        # the scheduler always serves HTTP; a free loopback port, not 8787, so runs coexist
        dashboard_address="127.0.0.1:0",
        # a worker heartbeat racing the scheduler's close logs a traceback: tasks report their own
        silence_logs=logging.CRITICAL,
        env={
            # numba, torch and BLAS run one thread per worker: the workers are the parallelism
            "OMP_NUM_THREADS": "1",
            "NUMBA_NUM_THREADS": "1",
            "MKL_NUM_THREADS": "1",
            "OPENBLAS_NUM_THREADS": "1",
            # the worker's statistical profiler samples every thread every 10 ms: CPU for a
            # dashboard nobody watches here
            "DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED": "False",
        },
    )


def _progress(total: int, done: int):
    return tqdm(
        total=total,
        initial=done,
        unit="task",
        desc="unit x temperature",
        disable=not sys.stderr.isatty(),
        smoothing=0.05,
    )


def run_tasks(
    tasks: list[dict[str, Any]],
    keys: list[str],
    fn: Callable[[dict[str, Any]], Any],
    on_done: Callable[[str, Any], None],
    workers: int | None = None,
    scheduler: str | None = None,
    already_done: int = 0,
) -> RunStats:
    """Run ``fn(task)`` for every task and call ``on_done(key, result)`` as each finishes.

    Raises :class:`~rig.errors.ExperimentError` after the run if any task failed on every
    try (those tasks have no result; the others are all handed over first).
    """
    stats = RunStats()
    bar = _progress(len(tasks) + already_done, already_done)
    t0 = time.perf_counter()
    try:
        if not tasks:
            pass
        elif workers == 0 and scheduler is None:
            for task, key in zip(tasks, keys, strict=True):
                try:
                    result = fn(task)
                except Exception as exc:  # reported after the run
                    stats.failed[key] = f"{type(exc).__name__}: {exc}"
                else:
                    on_done(key, result)
                    stats.ran += 1
                bar.update()
        else:
            _distributed(tasks, keys, fn, on_done, workers, scheduler, stats, bar)
    finally:
        bar.close()
        stats.seconds = time.perf_counter() - t0
    if stats.failed:
        key, why = next(iter(sorted(stats.failed.items())))
        raise ExperimentError(
            f"{len(stats.failed)} of {len(tasks)} tasks failed (first: {key}: {why}); "
            "the others are saved, --resume retries the failed ones"
        )
    return stats


def _distributed(tasks, keys, fn, on_done, workers, scheduler, stats, bar) -> None:
    from distributed import Client, as_completed

    cluster = None
    try:
        if scheduler is None:
            cluster = local_cluster(workers or default_workers())
            client = Client(cluster)
        else:
            try:
                client = Client(scheduler, timeout="20s")
            except OSError as exc:
                raise ExperimentError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
        with client:
            futures = client.map(fn, tasks, key=keys, pure=False, retries=RETRIES)
            by_future = dict(zip(futures, keys, strict=True))
            for future in as_completed(futures):
                key = by_future[future]
                if future.status == "error":
                    error = future.exception()
                    stats.failed[key] = f"{type(error).__name__}: {error}"
                else:
                    on_done(key, future.result())
                    stats.ran += 1
                future.release()
                bar.update()
    finally:
        if cluster is not None:
            cluster.close()
