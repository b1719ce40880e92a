"""Cascaded Tanks benchmark (Schoukens et al. 2016): free-run test RMSE of our identifiers.

Protocol (the official loader's): estimate on Est, test on Val; the first 50
measured Val outputs may initialise the model; report the free-run simulation
RMSE in volts over Val[50:]. Every model here starts its free run at sample 50
from the measured outputs just before it. Val is never used for training or for
any choice: the recipe's settings (delays, ensemble size, median) were chosen by
the 4-fold cross-validation on Est that ``--cv`` prints (train on three quarters
of Est, free-run the held-out quarter from its own first 50 samples).

Printed side by side: the paper's recipe (NARX trained one-step-ahead), NARX
trained on simulation error (LM on free-run windows of growing length, best of
the restarts by free-run error on Est), our recipe (the median of the free runs
of several such networks, each trained from its own seed), the median of as many
neural state-space models (rig.ident.statespace, the ``--ss-*`` settings),
ARX and Hammerstein, all with the sensor's 10 V limit inside the recurrence.

    .venv/bin/python benchmarks/cascaded_tanks.py [--csv PATH] [--members 8] [--cv]
"""

from __future__ import annotations

import argparse
import itertools
import time
from pathlib import Path

import numpy as np
import torch

from rig.ident import (
    TrainConfig,
    error_metrics,
    fit_arx,
    fit_hammerstein,
    train_narx,
)
from rig.ident.train import train_narx_segments, train_segments

DATA = (
    Path(__file__).resolve().parents[2]
    / "shared"
    / "datasets"
    / "cascaded-tanks"
    / "dataBenchmark.csv"
)
INIT = 50
UPPER = 10.0  # the level sensor saturates at 10 V
PUBLISHED = {
    "best linear approximation": 0.76,
    "PNLSS": 0.45,
    "NLSS2": 0.34,
    "continuous-time SUBNET": 0.31,
    "well-posed neural state space": 0.25,
}


def load(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    d = np.genfromtxt(path, delimiter=",", names=True)
    return d["uEst"], d["yEst"], d["uVal"], d["yVal"], float(d["Ts"][0])


def free_run(model, u: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Free run from sample INIT on, started from the measured outputs before it."""
    start = INIT - model.n0
    out = np.array(y, dtype=float)
    out[start:] = model.simulate(u[start:], y[start:INIT])
    return out


class MedianEnsemble:
    """Several NARX networks run side by side; the output is the median of theirs."""

    def __init__(self, members: list) -> None:
        self.members = members
        self.n0 = max(m.n0 for m in members)

    def simulate(self, u: np.ndarray, y_init: np.ndarray) -> np.ndarray:
        return np.median([m.simulate(u, y_init) for m in self.members], axis=0)

    def predict(self, u: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.median([m.predict(u, y) for m in self.members], axis=0)


def recipe_config(args, seed: int, lower: float) -> TrainConfig:
    return TrainConfig(
        na=args.na,
        nb=args.nb,
        nk=1,
        hidden=(args.hidden,),
        restarts=1,
        mode="simulation",
        horizons=(50, 200, 1000),
        sim_max_iter=100,
        val_fraction=0.0,
        output_limits=(lower, UPPER),
        seed=seed,
        progress=False,
    )


def add_ss_arguments(ap: argparse.ArgumentParser) -> None:
    """The neural state-space settings (chosen by ``benchmarks/model_class.py --tanks --cv``)."""
    ap.add_argument("--ss-na", type=int, default=4, help="ss encoder: output delays")
    ap.add_argument("--ss-nb", type=int, default=4, help="ss encoder: input delays")
    ap.add_argument("--ss-states", type=int, default=3)
    ap.add_argument("--ss-encoder", type=int, default=8, help="ss encoder tanh units")
    ap.add_argument("--ss-hidden", type=int, default=8, help="ss state network tanh units")
    ap.add_argument("--ss-horizons", type=int, nargs="+", default=[50, 200])
    ap.add_argument("--ss-iter", type=int, default=30, help="LM iterations per horizon")
    ap.add_argument("--ss-one-step-weight", type=float, default=0.1)


def ss_config(args, seed: int, lower: float) -> TrainConfig:
    """One neural state-space model (rig.ident.statespace) of the ``--ss-*`` settings."""
    return TrainConfig(
        na=args.ss_na,
        nb=args.ss_nb,
        nk=1,
        hidden=(args.ss_hidden,),
        restarts=1,
        mode="simulation",
        model_class="ss",
        state_size=args.ss_states,
        encoder_hidden=args.ss_encoder,
        horizons=tuple(args.ss_horizons),
        max_iter=20,
        sim_max_iter=args.ss_iter,
        one_step_weight=args.ss_one_step_weight,
        val_fraction=0.0,
        output_limits=(lower, UPPER),
        seed=seed,
        progress=False,
    )


def train_ensemble(
    u: np.ndarray, y: np.ndarray, args, dt: float, config=recipe_config
) -> MedianEnsemble:
    lower = float(y.min()) - 1.0
    return MedianEnsemble(
        [
            train_segments([(u, y)], config(args, args.seed + i, lower), dt=dt)
            for i in range(args.members)
        ]
    )


def cross_validate(ue: np.ndarray, ye: np.ndarray, args, dt: float, folds: int = 4) -> None:
    """Est-only model selection: free-run RMSE on each held-out quarter of Est."""
    n = len(ye)
    edges = np.linspace(0, n, folds + 1).astype(int)
    med, single = [], []
    torch.set_num_threads(1)
    for i, (a, b) in enumerate(itertools.pairwise(edges)):
        train = [(ue[lo:hi], ye[lo:hi]) for lo, hi in ((0, a), (b, n)) if hi - lo > INIT]
        lower = float(min(y.min() for _, y in train)) - 1.0
        runs = [
            free_run(
                train_narx_segments(
                    train, recipe_config(args, args.seed + 1000 * i + j, lower), dt=dt
                ),
                ue[a:b],
                ye[a:b],
            )
            for j in range(args.members)
        ]
        single += [error_metrics(ye[a:b], r, INIT)["rmse"] for r in runs]
        med.append(error_metrics(ye[a:b], np.median(runs, axis=0), INIT)["rmse"])
        print(
            f"fold {i + 1} (Est[{a}:{b}] held out): median of {args.members} {med[-1]:.3f} V, "
            f"members {min(single[-args.members :]):.3f}-{max(single[-args.members :]):.3f} V",
            flush=True,
        )
    print(
        f"Est {folds}-fold CV, na={args.na} nb={args.nb} H={args.hidden}: "
        f"median ensemble {_rms(med):.3f} V, "
        f"single networks {_rms(single):.3f} V (RMS over folds)"
    )


def _rms(values: list[float]) -> float:
    return float(np.sqrt(np.mean(np.square(values))))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--csv", type=Path, default=DATA)
    ap.add_argument("--na", type=int, default=2)
    ap.add_argument("--nb", type=int, default=4)
    ap.add_argument("--hidden", type=int, default=3)
    ap.add_argument("--restarts", type=int, default=3, help="restarts of the single-network rows")
    ap.add_argument("--members", type=int, default=8, help="networks in the median ensemble")
    ap.add_argument("--seed", type=int, default=0)
    add_ss_arguments(ap)
    ap.add_argument(
        "--cv",
        action="store_true",
        help="print the Est-only cross-validation instead (never reads Val)",
    )
    args = ap.parse_args()

    ue, ye, uv, yv, ts = load(args.csv)
    if args.cv:
        del uv, yv
        cross_validate(ue, ye, args, ts)
        return
    limits = (float(ye.min()) - 1.0, UPPER)
    common = {
        "na": args.na,
        "nb": args.nb,
        "nk": 1,
        "hidden": (args.hidden,),
        "restarts": args.restarts,
        "val_fraction": 0.0,
        "output_limits": limits,
        "seed": args.seed,
        "progress": True,
    }
    rows = []

    def report(name, model, seconds):
        free = error_metrics(yv, free_run(model, uv, yv), INIT)
        one = error_metrics(yv, model.predict(uv, yv), INIT)
        train = error_metrics(ye, free_run(model, ue, ye), INIT)
        rows.append((name, free["rmse"], free["fit_percent"], one["rmse"], train["rmse"], seconds))

    t = time.perf_counter()
    one = train_narx(ue, ye, TrainConfig(mode="one_step", **common), dt=ts)
    report("NARX, one-step LM (paper's recipe)", one, time.perf_counter() - t)
    t = time.perf_counter()
    sim = train_narx(
        ue,
        ye,
        TrainConfig(mode="simulation", horizons=(50, 200, 1000), sim_max_iter=100, **common),
        dt=ts,
    )
    report(f"NARX, simulation-error LM (best of {args.restarts})", sim, time.perf_counter() - t)
    t = time.perf_counter()
    ensemble = train_ensemble(ue, ye, args, ts)
    report(
        f"NARX, simulation-error LM, median of {args.members} (recipe)",
        ensemble,
        time.perf_counter() - t,
    )
    t = time.perf_counter()
    ss = train_ensemble(ue, ye, args, ts, ss_config)
    report(
        f"neural state space (ss), median of {args.members} (benchmarks/model_class.py)",
        ss,
        time.perf_counter() - t,
    )
    for name, fit in (
        ("ARX (least squares)", fit_arx),
        ("Hammerstein (least squares)", fit_hammerstein),
    ):
        t = time.perf_counter()
        model = fit(ue, ye, args.na, args.nb, dt=ts, output_limits=limits)
        report(name, model, time.perf_counter() - t)

    print(
        f"Cascaded Tanks, na={args.na} nb={args.nb} nk=1, {args.hidden} sigmoid units, "
        f"seed {args.seed}"
    )
    print(
        "| model | free-run test RMSE (V) | test fit % | one-step test RMSE (V) "
        "| free-run Est RMSE (V) | train s |"
    )
    print("|---|---|---|---|---|---|")
    for name, rmse, fit, one_rmse, train_rmse, seconds in rows:
        print(
            f"| {name} | {rmse:.3f} | {fit:.1f} | {one_rmse:.3f} | {train_rmse:.3f} "
            f"| {seconds:.1f} |"
        )
    print(
        "published free-run test RMSE (V): " + ", ".join(f"{k} {v}" for k, v in PUBLISHED.items())
    )
    best = rows[2][1]
    print(f"bar <= 0.45 V: {'met' if best <= 0.45 else 'NOT met'} ({best:.3f} V, the recipe)")


if __name__ == "__main__":
    main()
