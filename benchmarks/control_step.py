"""The controllers' own time per step, of two checkouts side by side in one run.

Each ``--tree DIR`` (a checkout's root; default: this one) gets a worker process with
``PYTHONPATH=DIR`` that builds the controller on the shipped models and runs it in a
closed loop on the offline plant (no bus: only ``Controller.update`` is timed, wall and
CPU time of the thread), over ``--seconds`` of the ``shifts`` reference, one step per
10 ms as in a realtime run (``--unpaced``: back to back, which on a loaded machine
mostly measures the scheduler: a busy loop is preempted every few ms, a process that
sleeps most of each period is not). The workers take turns, one reference each per
round, for ``--rounds`` rounds, so both see the same machine load; the table pools
every round. A worker uses only what every checkout since the
controllers' first version has (``make_controller``, ``Observation``, the plant), so
an older commit can be measured against this one:

    git archive HEAD~3 rig | tar -x -C /tmp/before
    .venv/bin/python benchmarks/control_step.py --tree /tmp/before --tree .
    .venv/bin/python benchmarks/control_step.py --controller pi --rounds 3
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def worker(controller: str, feedback: str, seconds: float, paced: bool) -> None:
    """Read a line per round from stdin; answer with one JSON line of per-step times (ms)."""
    import rig
    from rig.control.controllers import PREVIEW, Observation, make_controller
    from rig.control.model import ControlModel, VirtualSensor
    from rig.control.reference import build_reference
    from rig.plant import Plant, load_params
    from rig.tcu.clock import DeadlineSchedule

    model = ControlModel.load(rig.MODELS_DIR)
    ctl = make_controller(controller, model)
    reference = build_reference("shifts", duration=seconds)
    pcsv = model.line_pressure_duty(float(reference.p_ref.max()))
    plan = np.full(PREVIEW, pcsv)
    plant = Plant(load_params(), seed=1)
    # newer checkouts: the whole request before the run, and the step index (ilc needs both)
    with_step = "step" in Observation.__dataclass_fields__
    if hasattr(ctl, "prepare"):
        ctl.prepare(reference.p_ref)
    print(json.dumps({"ready": controller}), flush=True)
    for _ in sys.stdin:
        sol = 20.0
        plant.reset(pcsv, sol)
        ctl.start(pcsv, sol, float(reference.p_ref[0]))
        sensor = VirtualSensor(model) if feedback == "observer" else None
        if sensor is not None:
            sensor.start(pcsv, sol)
        wall, cpu = [], []
        schedule = DeadlineSchedule(0.01, max_catch_up=len(reference))
        for k in range(len(reference) - 1):
            if paced:
                schedule.wait()
            _, p_eff = plant.step(pcsv, sol)
            pressure = sensor.update(pcsv, sol) if sensor is not None else p_eff
            obs = Observation(
                pcsv, sol, pressure, sensor is not None, reference.preview(k + 1, PREVIEW + 1),
                plan,
                **({"step": k} if with_step else {}),
            )  # fmt: skip
            began, began_cpu = time.perf_counter(), time.thread_time()
            sol = ctl.update(obs)
            wall.append(time.perf_counter() - began)
            cpu.append(time.thread_time() - began_cpu)
        print(json.dumps({"wall_ms": np.multiply(wall, 1e3).tolist(),
                          "cpu_ms": np.multiply(cpu, 1e3).tolist()}), flush=True)  # fmt: skip


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--tree",
        type=Path,
        action="append",
        help="a checkout to measure (repeat; default: this one)",
    )
    parser.add_argument("--controller", default="mpc", help="registered controller (default mpc)")
    parser.add_argument("--feedback", choices=("sensor", "observer"), default="sensor")
    parser.add_argument("--seconds", type=float, default=5.0, help="shifts per round (s)")
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--unpaced", action="store_true", help="steps back to back, not 100 Hz")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        worker(args.controller, args.feedback, args.seconds, not args.unpaced)
        return 0
    trees = [tree.resolve() for tree in (args.tree or [ROOT])]
    workers = []
    for tree in trees:
        env = {**os.environ, "PYTHONPATH": str(tree)}
        cmd = [sys.executable, __file__, "--worker", "--controller", args.controller,
               "--feedback", args.feedback, "--seconds", str(args.seconds),
               *(["--unpaced"] if args.unpaced else [])]  # fmt: skip
        proc = subprocess.Popen(
            cmd, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
        )
        workers.append(proc)
    try:
        for proc in workers:
            assert proc.stdout is not None
            json.loads(proc.stdout.readline())  # built (and compiled) before any timing
        pooled: list[dict[str, list[float]]] = [{"wall_ms": [], "cpu_ms": []} for _ in trees]
        for _ in range(args.rounds):
            for proc, times in zip(workers, pooled, strict=True):
                assert proc.stdin is not None and proc.stdout is not None
                proc.stdin.write("run\n")
                proc.stdin.flush()
                result = json.loads(proc.stdout.readline())
                for key in times:
                    times[key] += result[key]
    finally:
        for proc in workers:
            if proc.stdin is not None:
                proc.stdin.close()
            proc.wait(30)
    load = os.getloadavg()
    print(
        f"{args.controller} ({args.feedback} feedback), {args.rounds} rounds of "
        f"{args.seconds:g} s of shifts per checkout, "
        f"{'back to back' if args.unpaced else 'paced at 100 Hz'}, taking turns; load average "
        f"{load[0]:.2f} on {os.cpu_count()} cores"
    )
    print(
        "| checkout | steps | wall p50 (ms) | wall p99 (ms) | wall max (ms) | CPU p50 | CPU p99 |"
    )
    print("|---|---|---|---|---|---|---|")
    for tree, times in zip(trees, pooled, strict=True):
        wall, cpu = np.array(times["wall_ms"]), np.array(times["cpu_ms"])
        print(
            f"| {tree} | {len(wall)} | {np.percentile(wall, 50):.3f} | "
            f"{np.percentile(wall, 99):.3f} | {wall.max():.2f} | {np.percentile(cpu, 50):.3f} | "
            f"{np.percentile(cpu, 99):.3f} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
