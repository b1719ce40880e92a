"""Would a kernel batched over units pay? The share of a unit's simulation outside the kernel.

For ``--units`` units (SOL coil resistance stepped by 0.01 ohm) x the five validations at
40 C, one run: the CPU time of ``rig.plant.simulate`` per experiment (parameter derivation,
settling, the experiment, noise), against the CPU time of the compiled ``kernel.run`` over
the experiment alone, and of the compiled settling alone. What is neither is the most that
simulating many units in one compiled call could save.

    .venv/bin/python benchmarks/fleet_kernel_share.py [--units N]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from rig.fleet.spec import VALIDATIONS
from rig.plant import STEP_S, Plant, kernel, load_params, simulate
from rig.profiles import build_profile


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--units", type=int, default=6)
    args = parser.parse_args()
    profiles = [build_profile(name) for name in VALIDATIONS]
    simulate(profiles[0], seed=1)  # compiled code loaded
    units = [
        load_params(overrides={"apc.sol_coil_resistance_ohm": 3.0 + 0.01 * i})
        for i in range(args.units)
    ]
    c0 = time.process_time()
    for params in units:
        for profile in profiles:
            simulate(profile, params=params, seed=1)
    whole = time.process_time() - c0
    run = settle = 0.0
    for params in units:
        for profile in profiles:
            plant = Plant(params, seed=1)
            c0 = time.process_time()
            plant._settle(profile.pcsv_duty[0], profile.sol_duty[0])
            settle += time.process_time() - c0
            plant.reset(profile.pcsv_duty[0], profile.sol_duty[0])
            u_p = np.ascontiguousarray(profile.pcsv_duty, dtype=float)
            u_s = np.ascontiguousarray(profile.sol_duty, dtype=float)
            out = np.empty((u_p.size, 2))
            c0 = time.process_time()
            kernel.run(plant._x, plant._prm, plant._pwm, u_p, u_s, 0.0, STEP_S, plant._h_max, out)
            run += time.process_time() - c0
    rest = whole - run - settle
    print(f"{args.units} units x {len(profiles)} validations, CPU s:")
    print(f"  simulate, whole          {whole:7.2f}")
    print(f"  kernel.run (experiment)  {run:7.2f}  {100 * run / whole:5.1f} %")
    print(f"  settling (compiled)      {settle:7.2f}  {100 * settle / whole:5.1f} %")
    print(f"  everything else          {rest:7.2f}  {100 * rest / whole:5.1f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
