"""Fleet throughput: the engine's per-task overhead, serial vs 1 vs 2 workers, side by side.

In one run, on the same ``--units`` evaluate tasks (the five validations at 40 C, shipped
models, the default fleet's tolerances):

* the Dask per-task overhead: ``--noop`` empty tasks on the embedded 2-worker cluster;
* the tasks serially in this process (``workers=0``), on the embedded cluster with one
  worker, and with two; each writes its Parquet parts into its own directory, and the
  three result tables must be byte-identical;
* engine overhead = t(1 worker) / t(serial) - 1; scaling loss = 1 - t(1) / (2 t(2)); the
  2-worker rate projected to 1,000 units (bar: <= 15 min), or measured with ``--units 1000``.

Each cluster is started and warmed up (one task's imports and compiled code on every
worker) before the timed tasks; its start is printed apart. CPU seconds count every
process involved (the scheduler runs in this one), so the CPU overhead holds on a busy
machine, where wall times measure the other jobs too (the load average is printed).
Bars (issue 14): overhead and scaling loss <= 5 %.

    .venv/bin/python benchmarks/fleet_speed.py [--units N] [--noop N]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import psutil
from distributed import Client

from rig.fleet.engine import local_cluster, run_tasks
from rig.fleet.spec import parse_fleet
from rig.fleet.store import RESULTS, RunDir
from rig.fleet.tasks import make_tasks, run_task, task_key

FLEET = """
units = {units}
seed = 1
oil_temps_c = [40.0]
experiments = ["mpc-slow", "mpc-step", "apc-slow", "apc-step", "combined"]
[params."apc.sol_coil_resistance_ohm"]
tolerance_percent = 5
[params."mpc.pcsv_coil_resistance_ohm"]
tolerance_percent = 5
[params."mpc.regulator_spring_preload_n"]
tolerance_percent = 3
[params."apc.feedback_valve_spring_preload_n"]
tolerance_percent = 5
[params."apc.return_spring_preload_n"]
tolerance_percent = 5
[params."oil.entrained_air_percent"]
nominal = 0.5
tolerance = 0.4
distribution = "uniform"
"""
TIME_BAR_S = 15 * 60
OVERHEAD_BAR = 0.05


def noop(task):
    return task


def _cpu(pids: list[int]) -> float:
    return sum(sum(psutil.Process(p).cpu_times()[:2]) for p in pids)


def timed(spec, out: Path, workers: int) -> tuple[float, float]:
    """Wall seconds of the tasks, and CPU seconds spent on them by every process involved.

    Serial: this process. Cluster: a started, warmed-up embedded cluster (its start is timed
    apart), run through the ``--scheduler`` path; CPU = this process (scheduler, client,
    writing the parts) + the worker processes.
    """
    store = RunDir(out, spec, "evaluate", resume=False)
    tasks = make_tasks(spec, "evaluate")
    keys = [task_key(t) for t in tasks]
    if workers == 0:
        t0, c0 = time.perf_counter(), time.process_time()
        run_tasks(tasks, keys, run_task, store.write_part, workers=0)
        seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    else:
        t0 = time.perf_counter()
        with local_cluster(workers) as cluster, Client(cluster) as client:
            pids = list(client.run(os.getpid).values())
            client.run(warm_up, tasks[0])  # imports and compiled-code loading, on every worker
            started = time.perf_counter() - t0
            w0, c0, t0 = _cpu(pids), time.process_time(), time.perf_counter()
            run_tasks(tasks, keys, run_task, store.write_part, scheduler=cluster.scheduler_address)
            seconds = time.perf_counter() - t0
            cpu = time.process_time() - c0 + _cpu(pids) - w0
        print(f"  ({workers} worker(s): cluster start and warm-up {started:.1f} s)")
    store.collect()
    return seconds, cpu


def warm_up(task) -> None:
    run_task({**task, "experiments": task["experiments"][:1]})


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--units", type=int, default=20)
    parser.add_argument("--noop", type=int, default=400)
    args = parser.parse_args()
    spec = parse_fleet(FLEET.format(units=args.units), "benchmark fleet")
    print(f"load average before: {os.getloadavg()[0]:.2f}; {os.cpu_count()} cores")

    walls = {}
    for n in (1, args.noop):
        t0 = time.perf_counter()
        run_tasks(
            [{"i": i} for i in range(n)],
            [f"noop-{i}" for i in range(n)],
            noop,
            lambda k, r: None,
            workers=2,
        )
        walls[n] = time.perf_counter() - t0
    per_task = (walls[args.noop] - walls[1]) / (args.noop - 1)
    print(
        f"embedded 2-worker cluster: start + 1 empty task + stop {walls[1]:.2f} s; "
        f"per further empty task {1e3 * per_task:.2f} ms ({args.noop} tasks)"
    )

    with tempfile.TemporaryDirectory(prefix="fleet-bench-") as tmp:
        warm_up(make_tasks(spec, "evaluate")[0])
        t_serial, cpu_serial = timed(spec, Path(tmp) / "serial", 0)
        t_one, cpu_one = timed(spec, Path(tmp) / "one", 1)
        t_two, cpu_two = timed(spec, Path(tmp) / "two", 2)
        same = all(
            (Path(tmp) / d / RESULTS).read_bytes() == (Path(tmp) / "serial" / RESULTS).read_bytes()
            for d in ("one", "two")
        )
    overhead = t_one / t_serial - 1.0
    loss = 1.0 - t_one / (2.0 * t_two)
    per_unit = t_two / args.units
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    print(f"{args.units} units x 5 validations at 40 C, shipped models:")
    print(
        f"  serial, one process   {t_serial:8.1f} s  ({t_serial / args.units:.2f} s/unit wall, "
        f"{cpu_serial / args.units:.2f} s/unit CPU)"
    )
    print(
        f"  embedded, 1 worker    {t_one:8.1f} s  engine overhead {100 * overhead:+.1f} % wall, "
        f"{100 * (cpu_one / cpu_serial - 1):+.1f} % CPU"
    )
    print(
        f"  embedded, 2 workers   {t_two:8.1f} s  1->2 scaling loss {100 * loss:+.1f} % wall, "
        f"CPU {100 * (cpu_two / cpu_serial - 1):+.1f} % over serial"
    )
    print(f"  result tables byte-identical: {same}")
    projected = per_unit * 1000
    print(
        f"1,000 units on 2 idle cores from the serial CPU time: "
        f"{cpu_serial / args.units * 1000 / 2 / 60:.1f} min"
    )
    print(
        f"1,000 units at the 2-worker rate: {projected / 60:.1f} min "
        f"(bar {TIME_BAR_S / 60:.0f} min: {'met' if projected <= TIME_BAR_S else 'NOT met'})"
    )
    print(
        f"bars: overhead <= 5 % {'met' if overhead <= OVERHEAD_BAR else 'NOT met'}; "
        f"scaling loss <= 5 % {'met' if loss <= OVERHEAD_BAR else 'NOT met'}"
    )
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
