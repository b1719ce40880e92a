"""Plant speed: simulated seconds per CPU second for one plant on one core, and accuracy.

Measures, in one run and on the same input (a 50-sine multisine plus steps):

* the compiled plant (numba kernel) through ``Plant.run`` and through ``Plant.step``
  (one call per 10 ms step, as the emulated TCU drives it);
* its error (max abs, bar) against the same plant integrated with a 10x finer substep;
* the very same right-hand side and integrator in plain CPython (``NUMBA_DISABLE_JIT=1``
  in a child process), on a short stretch of the input, so the ratio is side by side;
* with ``--baseline REF``: the kernel of git revision REF (``git show REF:rig/plant/kernel.py``
  into a temporary module, compiled without cache) against the current one, both through
  ``kernel.run`` and ``kernel.advance`` (one call per step) on the same settled state,
  interleaved, best of ``--repeat``; the outputs and final states must be bit-identical.

CPU time is ``time.process_time`` of the measuring process. Bar (issue 2): at least
50x real time with at most 0.05 bar error.

    .venv/bin/python benchmarks/plant_speed.py [--oil-temp C] [--plain-seconds S]
        [--baseline main --repeat 3]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType

import numpy as np

from rig.plant import STEP_S, Plant, kernel, load_params
from rig.profiles import build_profile

SPEED_BAR = 50.0
ERROR_BAR = 0.05


def benchmark_input(seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """20 s of the paper's 50-sine multisine on both inputs, then 9 steps of 1 s on both."""
    multi = build_profile(
        "multisine", duration=20.0, seed=seed, pcsv_range=(10, 30), sol_range=(20, 100)
    )
    steps = build_profile("step", pcsv_range=(10, 30), sol_range=(20, 100), levels=5, period=1.0)
    return (
        np.concatenate([multi.pcsv_duty, steps.pcsv_duty]),
        np.concatenate([multi.sol_duty, steps.sol_duty]),
    )


def timed_run(params, oil_temp_c: float, pcsv: np.ndarray, sol: np.ndarray, per_step: bool = False):
    plant = Plant(params, oil_temp_c=oil_temp_c, noise=False)
    plant.reset(pcsv[0], sol[0])
    start = time.process_time()
    if per_step:
        out = np.array([plant.step(a, b) for a, b in zip(pcsv.tolist(), sol.tolist(), strict=True)])
        p_line, p_eff = out[:, 0], out[:, 1]
    else:
        p_line, p_eff = plant.run(pcsv, sol)
    cpu = time.process_time() - start
    return cpu, p_line, p_eff


def baseline_kernel(ref: str) -> ModuleType:
    """The plant kernel of git revision ``ref`` as a module of its own (numba cache off)."""
    root = Path(__file__).resolve().parent.parent
    source = subprocess.run(
        ["git", "-C", str(root), "show", f"{ref}:rig/plant/kernel.py"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    path = Path(tempfile.mkdtemp(prefix="plant-baseline-")) / "baseline_kernel.py"
    path.write_text(source.replace("cache=True", "cache=False"))
    spec = importlib.util.spec_from_file_location("baseline_kernel", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def kernel_times(module: ModuleType, plant: Plant, pcsv: np.ndarray, sol: np.ndarray):
    """CPU seconds of ``module.run`` and of one ``module.advance`` call per step, from the
    plant's settled state; returns (run s, advance s, outputs, final state)."""
    x, pwm = plant._x.copy(), plant._pwm.copy()
    out = np.empty((pcsv.size, 2))
    start = time.process_time()
    module.run(x, plant._prm, pwm, pcsv, sol, 0.0, STEP_S, plant._h_max, out)
    cpu_run = time.process_time() - start
    x2, pwm2, work = plant._x.copy(), plant._pwm.copy(), np.empty((6, kernel.N_STATES))
    out2 = np.empty_like(out)
    start = time.process_time()
    for k, (a, b) in enumerate(zip(pcsv.tolist(), sol.tolist(), strict=True)):
        out2[k] = module.advance(x2, plant._prm, pwm2, a, b, k * STEP_S, STEP_S, plant._h_max, work)
    cpu_advance = time.process_time() - start
    assert np.array_equal(out, out2) and np.array_equal(x, x2)
    return cpu_run, cpu_advance, out, x


def compare_baseline(ref: str, params, oil_temp_c: float, pcsv, sol, repeat: int) -> bool:
    """Print the baseline and current kernel side by side; return whether they agree bit for bit."""
    old = baseline_kernel(ref)
    plant = Plant(params, oil_temp_c=oil_temp_c, noise=False)
    plant.reset(pcsv[0], sol[0])
    for module in (old, kernel):  # compile (baseline) or load from cache (current)
        kernel_times(module, plant, pcsv[:5], sol[:5])
    best = {name: [np.inf, np.inf] for name in ("baseline", "current")}
    results = {}
    for _ in range(repeat):
        for name, module in (("baseline", old), ("current", kernel)):
            cpu_run, cpu_advance, out, x = kernel_times(module, plant, pcsv, sol)
            best[name] = [min(best[name][0], cpu_run), min(best[name][1], cpu_advance)]
            results[name] = (out, x)
    same = all(
        np.array_equal(a, b) for a, b in zip(results["baseline"], results["current"], strict=True)
    )
    us = {name: [1e6 * c / pcsv.size for c in cpu] for name, cpu in best.items()}
    print(f"kernel {ref} vs current, best of {repeat}, load average {os.getloadavg()[0]:.2f}:")
    for i, how in enumerate(("kernel.run", "kernel.advance per step")):
        print(
            f"  {how:24s}: {ref} {us['baseline'][i]:6.1f} us/step, current "
            f"{us['current'][i]:6.1f} us/step, {us['baseline'][i] / us['current'][i]:.2f}x faster"
        )
    print(f"  outputs and final state bit-identical: {'yes' if same else 'NO'}")
    return same


def plain_child(oil_temp_c: float, n_steps: int) -> None:
    """In the child (numba disabled): time ``n_steps`` of the benchmark input, print JSON."""
    pcsv, sol = benchmark_input()
    params = load_params()
    plant = Plant(params, oil_temp_c=oil_temp_c, noise=False)  # settling is outside the timing
    start = time.process_time()
    plant.run(pcsv[:n_steps], sol[:n_steps])
    print(json.dumps({"cpu": time.process_time() - start, "steps": n_steps}))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--oil-temp", type=float, default=40.0, metavar="C")
    parser.add_argument(
        "--plain-seconds",
        type=float,
        default=0.2,
        metavar="S",
        help="simulated seconds for the plain-CPython run (default 0.2)",
    )
    parser.add_argument(
        "--baseline",
        metavar="REF",
        help="also time the kernel of git revision REF side by side (e.g. main)",
    )
    parser.add_argument("--repeat", type=int, default=3, help="runs per kernel for --baseline")
    parser.add_argument("--plain-child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    n_plain = max(1, round(args.plain_seconds / STEP_S))
    if args.plain_child:
        plain_child(args.oil_temp, n_plain)
        return 0

    pcsv, sol = benchmark_input()
    sim_s = pcsv.size * STEP_S
    params = load_params()
    substep_ms = params["numerics.substep_ms"]
    fine = params.replace({"numerics.substep_ms": substep_ms / 10})
    timed_run(params, args.oil_temp, pcsv[:10], sol[:10])  # load the compiled kernel from cache

    cpu_run, p_line, p_eff = timed_run(params, args.oil_temp, pcsv, sol)
    cpu_step, step_line, step_eff = timed_run(params, args.oil_temp, pcsv, sol, per_step=True)
    assert np.array_equal(step_eff, p_eff) and np.array_equal(step_line, p_line)
    cpu_ref, ref_line, ref_eff = timed_run(fine, args.oil_temp, pcsv, sol)
    err_line = float(np.max(np.abs(p_line - ref_line)))
    err_eff = float(np.max(np.abs(p_eff - ref_eff)))
    cpu_short, _, _ = timed_run(params, args.oil_temp, pcsv[:n_plain], sol[:n_plain])

    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    child = subprocess.run(
        [
            sys.executable,
            __file__,
            "--plain-child",
            "--oil-temp",
            str(args.oil_temp),
            "--plain-seconds",
            str(args.plain_seconds),
        ],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    plain = json.loads(child.stdout.strip().splitlines()[-1])

    speed_run = sim_s / cpu_run
    speed_step = sim_s / cpu_step
    speed_plain = plain["steps"] * STEP_S / plain["cpu"]
    speed_short = n_plain * STEP_S / cpu_short
    print("plant speed, one plant on one core (CPU time: time.process_time)")
    print(
        f"input: 50-sine multisine 20 s + 9 steps of 1 s (PCSV 10-30 %, SOL 20-100 %), "
        f"oil {args.oil_temp:g} C, noise off"
    )
    print(
        f"integration: RK4, substep {substep_ms:g} ms ({round(10 / substep_ms)} per 10 ms step), "
        "segments split at SOL PWM edges and hard-stop contacts"
    )
    print(
        f"compiled (numba), Plant.run : {sim_s:6.2f} s simulated in {cpu_run:6.3f} s CPU = "
        f"{speed_run:7.1f}x real time"
    )
    print(
        f"compiled (numba), Plant.step: {sim_s:6.2f} s simulated in {cpu_step:6.3f} s CPU = "
        f"{speed_step:7.1f}x real time (one call per 10 ms step)"
    )
    print(
        f"error vs substep {substep_ms / 10:g} ms reference ({cpu_ref:.2f} s CPU): "
        f"max |dp_line| = {err_line:.4f} bar, max |dp_eff| = {err_eff:.4f} bar"
    )
    print(
        f"plain CPython, same code (NUMBA_DISABLE_JIT=1): "
        f"{plain['steps'] * STEP_S:.2f} s simulated in "
        f"{plain['cpu']:.2f} s CPU = {speed_plain:.3f}x real time"
    )
    print(
        f"compiled on the same {n_plain * STEP_S:.2f} s: {speed_short:.1f}x real time; "
        f"compiled / plain = {speed_short / speed_plain:,.0f}x"
    )
    ok = min(speed_run, speed_step) >= SPEED_BAR and max(err_line, err_eff) <= ERROR_BAR
    if args.baseline:
        ok = compare_baseline(args.baseline, params, args.oil_temp, pcsv, sol, args.repeat) and ok
    print(
        f"bar: >= {SPEED_BAR:g}x real time with <= {ERROR_BAR:g} bar error: "
        f"{'PASS' if ok else 'FAIL'}"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
