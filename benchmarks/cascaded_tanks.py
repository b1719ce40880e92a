"""Cascaded Tanks benchmark (Schoukens et al. 2016): free-run test RMSE of our identifiers.

Protocol (the official loader's): estimate on Est, test on Val; the first 50
measured Val outputs may initialise the model; report the free-run simulation
RMSE in volts over Val[50:]. Val is never used for training or for choosing
among restarts and hidden sizes: selection uses the free-run error on Est.

Printed side by side: the paper's recipe (NARX trained one-step-ahead), NARX
trained on simulation error (LM on free-run windows of growing length), ARX and
Hammerstein, all on the same delays and with the sensor's 10 V limit.

    .venv/bin/python benchmarks/cascaded_tanks.py [--csv PATH] [--restarts 4]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from rig.ident import TrainConfig, error_metrics, fit_arx, fit_hammerstein, train_narx

DATA = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "cascaded-tanks" / "dataBenchmark.csv"
INIT = 50
PUBLISHED = {"best linear approximation": 0.76, "PNLSS": 0.45, "NLSS2": 0.34,
             "continuous-time SUBNET": 0.31, "well-posed neural state space": 0.25}


def load(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    d = np.genfromtxt(path, delimiter=",", names=True)
    return d["uEst"], d["yEst"], d["uVal"], d["yVal"], float(d["Ts"][0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--csv", type=Path, default=DATA)
    ap.add_argument("--na", type=int, default=2)
    ap.add_argument("--nb", type=int, default=2)
    ap.add_argument("--hidden", type=int, nargs="+", default=[3])
    ap.add_argument("--restarts", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    ue, ye, uv, yv, ts = load(args.csv)
    limits = (float(ye.min()) - 1.0, 10.0)  # the level sensor saturates at 10 V
    common = dict(na=args.na, nb=args.nb, nk=1, hidden=tuple(args.hidden), restarts=args.restarts,
                  val_fraction=0.0, output_limits=limits, seed=args.seed, progress=True)
    rows = []

    def report(name, model, seconds):
        free = error_metrics(yv, model.simulate(uv, yv[:INIT]), INIT)
        one = error_metrics(yv, model.predict(uv, yv), INIT)
        train = error_metrics(ye, model.simulate(ue, ye[:INIT]), INIT)
        rows.append((name, free["rmse"], free["fit_percent"], one["rmse"], train["rmse"], seconds))

    t = time.perf_counter()
    one = train_narx(ue, ye, TrainConfig(mode="one_step", **common), dt=ts)
    report("NARX, one-step LM (paper's recipe)", one, time.perf_counter() - t)
    t = time.perf_counter()
    sim = train_narx(ue, ye, TrainConfig(mode="simulation", horizons=(50, 200, 1000), sim_max_iter=100, **common),
                     dt=ts)
    report("NARX, simulation-error LM", sim, time.perf_counter() - t)
    for name, fit in (("ARX (least squares)", fit_arx), ("Hammerstein (least squares)", fit_hammerstein)):
        t = time.perf_counter()
        model = fit(ue, ye, args.na, args.nb, dt=ts, output_limits=limits)
        report(name, model, time.perf_counter() - t)

    print(f"Cascaded Tanks, na={args.na} nb={args.nb} nk=1, hidden {args.hidden}, {args.restarts} restarts, "
          f"seed {args.seed}; selected H={sim.hidden} (simulation), H={one.hidden} (one-step)")
    print("| model | free-run test RMSE (V) | test fit % | one-step test RMSE (V) | free-run Est RMSE (V) | train s |")
    print("|---|---|---|---|---|---|")
    for name, rmse, fit, one_rmse, train_rmse, seconds in rows:
        print(f"| {name} | {rmse:.3f} | {fit:.1f} | {one_rmse:.3f} | {train_rmse:.3f} | {seconds:.1f} |")
    print("published free-run test RMSE (V): " + ", ".join(f"{k} {v}" for k, v in PUBLISHED.items()))
    print(f"bar <= 0.45 V: {'met' if rows[1][1] <= 0.45 else 'NOT met'} ({rows[1][1]:.3f} V)")


if __name__ == "__main__":
    main()
