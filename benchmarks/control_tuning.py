"""The MPC's tuned weights, selected on the tuning set only, never on the evaluation presets.

The shift presets (upshift, downshift, shifts) and the units of ``benchmarks/control.py``
(the default unit, and production-band units 1-3) are where the bars are measured;
selecting on them would make those figures training figures. So the MPC's two weights,
``move_weight`` (the penalty on SOL moves) and ``offset_gain`` (how fast sensor feedback
corrects the model's SOL offset), are chosen here on:

- the tuning reference (:func:`rig.control.reference.tuning_reference`, seed
  :data:`~rig.control.reference.TUNING_SEED`): up- and down-shifts in random order with
  drawn levels and timing, ``--seconds`` long (default 30);
- two tuning units: the default unit and production-band unit :data:`TUNING_UNIT`
  (:func:`rig.suite.units.draw_unit`), at plant noise seeds :data:`NOISE_SEEDS`;
- MPC with sensor feedback (the offset only acts on sensor feedback; the virtual sensor's
  MPC takes the same weights).

Every pair of the grid runs the real loop (:class:`rig.control.loop.ControlLoop`, lockstep)
against a TCU core with the unit's plant in this process (python-can's virtual bus). The
selection: the lowest RMSE pooled over both units among the pairs whose fill overshoot
stays within 0.3 bar on both (the issue's spec, on the tuning set). PI takes no part: its
gains come from the SIMC rule on the model alone. The table is printed with the
selection and whether :class:`~rig.control.controllers.MpcController`'s defaults are it.

    .venv/bin/python benchmarks/control_tuning.py
    .venv/bin/python benchmarks/control_tuning.py --seconds 10 --move-weights 0.002 0.01
"""

from __future__ import annotations

import argparse
import inspect
import itertools
import os
import sys
import time

import can
import numpy as np

import rig
from rig.control.controllers import MpcController, make_controller
from rig.control.loop import ControlLoop
from rig.control.metrics import run_metrics
from rig.control.model import ControlModel
from rig.control.reference import TUNING_SEED, tuning_reference
from rig.excite.inprocess import lockstep_tcu
from rig.plant import Plant
from rig.suite.units import draw_unit

#: The production-band unit of the tuning set (the suite and the benchmarks use others).
TUNING_UNIT = 101
#: Plant noise seeds of the tuning runs, per unit (the benchmark's TCUs run seeds 7 and 8).
NOISE_SEEDS = (21, 22)
MOVE_WEIGHTS = (5e-4, 1e-3, 2e-3, 5e-3, 1e-2, 2e-2, 5e-2)
OFFSET_GAINS = (0.0, 0.02, 0.05, 0.1, 0.2)
#: The fill overshoot a selected pair must keep on the tuning set (bar): the issue's spec.
MAX_FILL_OVERSHOOT = 0.3


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=30.0, help="tuning reference length")
    parser.add_argument("--move-weights", type=float, nargs="+", default=MOVE_WEIGHTS)
    parser.add_argument("--offset-gains", type=float, nargs="+", default=OFFSET_GAINS)
    args = parser.parse_args(argv)
    started = time.perf_counter()
    model = ControlModel.load(rig.MODELS_DIR)
    reference = tuning_reference(TUNING_SEED, args.seconds)
    units = (0, TUNING_UNIT)
    pairs = list(itertools.product(args.move_weights, args.offset_gains))
    rows = {pair: [] for pair in pairs}
    for unit, seed in zip(units, NOISE_SEEDS, strict=True):
        plant = Plant(draw_unit(unit).params, seed=seed)
        with (
            lockstep_tcu(plant, "control-tuning") as (channel, _),
            can.Bus(interface="virtual", channel=channel) as bus,
        ):
            loop = ControlLoop(bus, model)
            for move_weight, offset_gain in pairs:
                controller = make_controller(
                    "mpc", model, move_weight=move_weight, offset_gain=offset_gain
                )
                run = loop.run(reference, controller, progress=False)
                if run.aborted:
                    raise SystemExit(f"unit {unit}: run stopped early: {run.aborted}")
                e = run.p_meas - run.p_ref
                rows[(move_weight, offset_gain)].append((e[np.isfinite(e)], run_metrics(run)))
    print(
        f"MPC (sensor feedback) on the tuning reference (seed {TUNING_SEED}, {args.seconds:g} s, "
        f"{len(reference)} steps), units default and unit-{TUNING_UNIT:02d}; "
        f"load average {os.getloadavg()[0]:.2f}\n"
    )
    print(
        "| move_weight | offset_gain | RMSE default (bar) | RMSE unit "
        f"{TUNING_UNIT} (bar) | pooled RMSE (bar) | worst fill overshoot (bar) |"
    )
    print("|---|---|---|---|---|---|")
    scores = {}
    for pair, results in rows.items():
        pooled = float(np.sqrt(np.mean(np.concatenate([e for e, _ in results]) ** 2)))
        overshoot = max(m["fill_overshoot_bar"] or 0.0 for _, m in results)
        scores[pair] = (pooled, overshoot)
        rmse = " | ".join(f"{m['rmse_bar']:.3f}" for _, m in results)
        print(f"| {pair[0]:g} | {pair[1]:g} | {rmse} | {pooled:.3f} | {overshoot:.3f} |")
    allowed = {p: s for p, s in scores.items() if s[1] <= MAX_FILL_OVERSHOOT}
    if not allowed:
        print(f"\nno pair keeps the fill overshoot within {MAX_FILL_OVERSHOOT} bar")
        return 1
    best = min(allowed, key=lambda p: allowed[p][0])
    print(
        f"\nselected: move_weight {best[0]:g}, offset_gain {best[1]:g} (pooled RMSE "
        f"{scores[best][0]:.3f} bar, fill overshoot {scores[best][1]:.3f} bar)"
    )
    defaults = inspect.signature(MpcController.__init__).parameters
    current = (defaults["move_weight"].default, defaults["offset_gain"].default)
    print(
        f"MpcController defaults: move_weight {current[0]:g}, offset_gain {current[1]:g}: "
        + ("the selection" if current == best else "NOT the selection")
    )
    print(f"({time.perf_counter() - started:.0f} s wall)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
