"""Closed-loop control bars of issue 12, side by side in one run over the loopback hub.

1. Lockstep, default unit: PI+feedforward (sensor), MPC (sensor) and MPC (observer,
   sensorless) on the shift presets (upshift, downshift, 10 s of repeated shifts).
   Bars: MPC RMSE <= 0.6 x PI's; MPC fill overshoot <= 0.3 bar; MPC observer RMSE
   within 1.5 x MPC sensor's; controller compute p99 <= 2 ms.
2. Lockstep, model mismatch: the same cases on other units drawn from the production
   tolerance band (``--units``, default 1 2 3: ``rig.suite.units.draw_unit``, through
   ``rig tcu --plant-params``), controlled with the default unit's shipped models. Bar:
   MPC still <= 0.6 x PI, on every unit (each printed, and the worst).
   Then, beyond the bars, ``ilc`` against ``pi`` on 60 s of identical shifts (target
   4 bar), with each repeated shift's RMSE iteration by iteration.
3. Realtime (``--realtime``, instead of 1 and 2): MPC with sensor feedback on
   ``--seconds`` (default 60) of repeated shifts at 100 Hz against ``rig tcu --clock
   realtime``. Bar: 0 failsafe steps and 0 missed deadlines; prints both counts, the
   compute figures and the load average before and after the run, since the bar is
   for a quiet machine.

The MPC's weights are those ``benchmarks/control_tuning.py`` selects on the tuning
set; none of the references or units here takes part in that selection. Every figure
is printed as measured, with PASS or FALL SHORT per bar; ``--out DIR`` also gets the
figures and a JSON of every metrics row.

    .venv/bin/python benchmarks/control.py --out out/control-bench   # lockstep bars
    .venv/bin/python benchmarks/control.py --realtime                # 60 s realtime bar
    .venv/bin/python benchmarks/control.py --realtime --rt-priority 10   # under SCHED_FIFO
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import rig
from rig.bus import open_bus
from rig.bus.hub_process import HubProcess
from rig.campaign import Supervisor
from rig.control.metrics import metrics_table, run_metrics
from rig.control.reference import build_reference
from rig.control.stage import CASES, run_control_stage
from rig.suite.units import draw_unit, write_unit
from rig.vocab import Clock

PRESETS = ("upshift", "downshift", "shifts")


def pooled_rmse(stage, controller: str, feedback: str) -> float:
    """RMSE over every step of every preset of one case."""
    errors = [
        run.p_meas - run.p_ref
        for run in stage.runs
        if run.controller == controller and run.feedback == feedback
    ]
    e = np.concatenate(errors)
    e = e[np.isfinite(e)]
    return float(np.sqrt(np.mean(e**2)))


def case_max(stage, controller: str, feedback: str, key: str) -> float:
    values = [
        row[key]
        for row in stage.rows
        if row["controller"] == controller and row["feedback"] == feedback and row[key] is not None
    ]
    return max(values) if values else float("nan")


def verdict(ok: bool) -> str:
    return "PASS" if ok else "FALL SHORT"


def lockstep_part(hub, sup, tcu_args, out: Path | None, label: str):
    bus_args = ["-i", "rig_hub", "-c", hub.channel]
    tcu = sup.start_rig("rig tcu", ["tcu", *bus_args, "--clock", "lockstep", *tcu_args])
    try:
        with open_bus(None, interface="rig_hub", channel=hub.channel) as bus:
            stage = run_control_stage(
                bus,
                presets=PRESETS,
                cases=CASES,
                out_dir=None if out is None else out / label,
                progress=False,
            )
    finally:
        sup.stop(tcu)
    for row in stage.rows:
        row["unit"] = label
    return stage


def ilc_part(hub, sup, seconds: float) -> dict:
    """Beyond the bars: PI and ILC on ``seconds`` of identical shifts (target 4 bar)."""
    from rig.control.controllers import make_controller
    from rig.control.loop import ControlLoop
    from rig.control.model import ControlModel

    bus_args = ["-i", "rig_hub", "-c", hub.channel]
    tcu = sup.start_rig("rig tcu", ["tcu", *bus_args, "--clock", "lockstep", "--seed", "9"])
    try:
        model = ControlModel.load(rig.MODELS_DIR)
        reference = build_reference("shifts", duration=seconds, level=4.0)
        with open_bus(None, interface="rig_hub", channel=hub.channel) as bus:
            loop = ControlLoop(bus, model)
            pi = run_metrics(loop.run(reference, make_controller("pi", model), progress=False))
            ilc = make_controller("ilc", model)
            learnt = run_metrics(loop.run(reference, ilc, progress=False))
    finally:
        sup.stop(tcu)
    per_shift: dict[int, list[float]] = {}
    for number, _, rmse in ilc.history:
        per_shift.setdefault(number, []).append(rmse)
    return {"pi": pi, "ilc": learnt, "iterations": [v for v in per_shift.values() if len(v) > 1]}


def realtime_part(hub, sup, seconds: float, out: Path | None, rt_priority: int = 0) -> dict:
    """``seconds`` of shifts in realtime; with ``rt_priority``, controller and TCU under
    ``SCHED_FIFO`` at that priority (as ``rig control/tcu --rt-priority``)."""
    from rig.control.controllers import make_controller
    from rig.control.loop import ControlLoop
    from rig.control.model import ControlModel
    from rig.tcu.clock import use_realtime_priority

    load_before = os.getloadavg()
    bus_args = ["-i", "rig_hub", "-c", hub.channel]
    priority = ["--rt-priority", str(rt_priority)] if rt_priority else []
    tcu = sup.start_rig(
        "rig tcu", ["tcu", *bus_args, "--clock", "realtime", "--seed", "11", *priority]
    )
    try:
        model = ControlModel.load(rig.MODELS_DIR)
        if rt_priority and (problem := use_realtime_priority(rt_priority)) is not None:
            raise SystemExit(f"--rt-priority {rt_priority}: {problem}")
        with open_bus(None, interface="rig_hub", channel=hub.channel) as bus:
            run = ControlLoop(bus, model).run(
                build_reference("shifts", duration=seconds),
                make_controller("mpc", model),
                clock=Clock.REALTIME,
                progress=False,
            )
    finally:
        sup.stop(tcu)
    row = run_metrics(run)
    row["unit"] = "default (realtime)"
    row["load_average_before"] = [round(v, 2) for v in load_before]
    if out is not None:
        from rig.control.plot import plot_runs

        plot_runs([run], out / "realtime-shifts.png", title=f"{seconds:g} s of shifts, realtime")
    return row


def realtime_main(args) -> int:
    """The realtime bar alone: ``args.seconds`` of shifts, the counts and the load printed."""
    started = time.perf_counter()
    with HubProcess() as hub, Supervisor(ready_timeout=120.0) as sup:
        row = realtime_part(hub, sup, args.seconds, args.out, args.rt_priority)
    after = os.getloadavg()
    print(metrics_table([row]))
    before = row["load_average_before"]
    ok = row["failsafe_steps"] == 0 and row["missed_deadlines"] == 0
    print(
        f"\n- {verdict(ok)}: realtime {args.seconds:g} s of shifts at 100 Hz: "
        f"{row['failsafe_steps']} failsafe steps, {row['missed_deadlines']} missed deadlines "
        f"(bar 0 and 0); {row['steps']} steps, {row['lost_steps']} without an answer, RMSE "
        f"{row['rmse_bar']} bar, compute p50/p99/max {row['compute_ms_p50']}/"
        f"{row['compute_ms_p99']}/{row['compute_ms_max']} ms wall; load average "
        f"{before[0]:.2f} before, {after[0]:.2f} after, on {os.cpu_count()} cores"
        + (
            f"; controller and TCU under SCHED_FIFO priority {args.rt_priority}"
            if args.rt_priority
            else "; normal scheduling"
        )
    )
    print(f"\n({time.perf_counter() - started:.0f} s wall)")
    if args.out is not None:
        (args.out / "metrics-realtime.json").write_text(json.dumps([row], indent=1) + "\n")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, help="directory for figures and metrics JSON")
    parser.add_argument(
        "--units",
        type=int,
        nargs="+",
        default=[1, 2, 3],
        metavar="K",
        help="model mismatch: production-band units (rig.suite.units.draw_unit; default 1 2 3)",
    )
    parser.add_argument(
        "--realtime",
        action="store_true",
        help="the realtime bar only: --seconds of shifts against rig tcu --clock realtime",
    )
    parser.add_argument(
        "--seconds", type=float, default=60.0, metavar="S", help="realtime run (default 60)"
    )
    parser.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        metavar="N",
        help="realtime: controller and rig tcu under SCHED_FIFO at priority N (needs "
        "CAP_SYS_NICE; default 0, normal scheduling, which the bar is stated for)",
    )
    args = parser.parse_args(argv)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
    if args.realtime:
        return realtime_main(args)
    started = time.perf_counter()
    with (
        tempfile.TemporaryDirectory(prefix="rig-control-bench-") as tmp,
        HubProcess() as hub,
        Supervisor(ready_timeout=120.0) as sup,
    ):
        default = lockstep_part(hub, sup, ["--seed", "7"], args.out, "default")
        others = {}
        for k in args.units:
            unit = draw_unit(k)
            path = write_unit(unit, Path(tmp) / f"{unit.name}.toml")
            others[unit.name] = lockstep_part(
                hub,
                sup,
                ["--seed", str(8 + k), "--plant-params", str(path)],
                args.out,
                unit.name,
            )
        ilc = ilc_part(hub, sup, 60.0)
    rows = default.rows + [row for part in others.values() for row in part.rows]
    for row in rows:
        row["reference"] = f"{row['reference']} ({row['unit']})"
    print(metrics_table(rows))
    print()
    pi, mpc, obs = (pooled_rmse(default, c, f) for c, f in CASES)
    mismatch = {
        name: tuple(pooled_rmse(part, c, f) for c, f in CASES) for name, part in others.items()
    }
    worst = max(mismatch, key=lambda name: mismatch[name][1] / mismatch[name][0])
    pi_b, mpc_b, obs_b = mismatch[worst]
    overshoot = case_max(default, "mpc", "sensor", "fill_overshoot_bar")
    overshoot_obs = case_max(default, "mpc", "observer", "fill_overshoot_bar")
    overshoot_pi = case_max(default, "pi", "sensor", "fill_overshoot_bar")
    p99 = max(case_max(default, c, f, "compute_ms_p99") for c, f in CASES if c == "mpc")
    p99_pi = case_max(default, "pi", "sensor", "compute_ms_p99")
    cpu99 = max(case_max(default, c, f, "compute_cpu_ms_p99") for c, f in CASES if c == "mpc")
    load = os.getloadavg()
    bars = [
        (
            f"MPC/PI RMSE (shift presets, pooled): {mpc:.3f} / {pi:.3f} = {mpc / pi:.2f} "
            "(bar <= 0.6)",
            mpc / pi <= 0.6,
        ),
        (
            f"MPC fill overshoot: {overshoot:.3f} bar (observer {overshoot_obs:.3f}, "
            f"PI {overshoot_pi:.3f}) (bar <= 0.3)",
            overshoot <= 0.3,
        ),
        (
            f"MPC observer/sensor RMSE: {obs:.3f} / {mpc:.3f} = {obs / mpc:.2f} (bar <= 1.5)",
            obs / mpc <= 1.5,
        ),
        (
            "production-band units, default models: MPC/PI RMSE "
            + ", ".join(f"{n} {m / p:.2f}" for n, (p, m, _o) in mismatch.items())
            + f"; worst {worst}: {mpc_b:.3f} / {pi_b:.3f} = {mpc_b / pi_b:.2f} (observer "
            f"{obs_b:.3f}) (bar <= 0.6 on every unit)",
            mpc_b / pi_b <= 0.6,
        ),
        (
            f"MPC compute p99: {p99:.3f} ms wall, {cpu99:.3f} ms CPU (PI {p99_pi:.3f} ms wall; "
            f"load average {load[0]:.2f} on {os.cpu_count()} cores) (bar <= 2 ms, on wall time)",
            p99 <= 2.0,
        ),
    ]
    for text, ok in bars:
        print(f"- {verdict(ok)}: {text}")
    learning = "; ".join(
        " -> ".join(f"{v:.3f}" for v in errors) + " bar" for errors in ilc["iterations"]
    )
    print(
        f"- beyond the bars: ILC on 60 s of identical shifts (target 4 bar, default unit): RMSE "
        f"{ilc['ilc']['rmse_bar']:.3f} bar against PI's {ilc['pi']['rmse_bar']:.3f}; per shift, "
        f"iteration by iteration: {learning}"
    )
    print(f"\n({time.perf_counter() - started:.0f} s wall)")
    if args.out is not None:
        (args.out / "metrics.json").write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
