"""NARX against the neural state-space class (issue 11, item 6), side by side in one run.

Cascaded Tanks (``--tanks``): the protocol of ``benchmarks/cascaded_tanks.py`` (its loader and
free run, imported): estimate on Est, free-run test RMSE on Val[50:] from the 50 measured Val
outputs before it. NARX is that benchmark's recipe (the median of ``--members`` networks);
``ss`` is the median of ``--members`` state-space models of the settings below. Val is never
used for training or for a choice: ``--cv`` prints the 4-fold cross-validation on Est (train
on three quarters, free-run the held-out quarter) the ``ss`` settings were chosen by, and
reads Val not at all.

The rig (``--rig``): per unit, oil temperature and seed, the campaign of
``benchmarks/robust_ident.py`` (imported, ``--cache`` as there), then
``rig.ident.pipeline.identify`` trains the MPC, APC and coupled networks of each class from
scratch with the robust recipe (``rig.ident.recipe.default_config``, ``model_class``), and
prints validations 1-5 (one-step p99, free-run fit, free-run p99), the quality gate, the
training CPU and wall time of all networks, and with ``--suite`` the suite's families; then
the median and the worst over cases, never the best.

    .venv/bin/python benchmarks/model_class.py --tanks --seeds 0 1
    .venv/bin/python benchmarks/model_class.py --tanks --cv --ss-states 3 --ss-hidden 8
    .venv/bin/python benchmarks/model_class.py --rig --units 0 --seeds 0 1 --suite --cache C
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from cascaded_tanks import (
    DATA,
    INIT,
    MedianEnsemble,
    add_ss_arguments,
    free_run,
    load,
    ss_config,
)
from cascaded_tanks import recipe_config as narx_tanks_config
from robust_ident import (
    BARS,
    VALIDATIONS,
    _mark,
    campaign,
    count_passes,
    print_spread,
    suite_case,
    suite_line,
)

from rig.ident import error_metrics
from rig.ident.pipeline import identify
from rig.ident.recipe import ROBUST, default_config
from rig.ident.train import MODEL_CLASSES, NARX, SS, TrainConfig, train_segments
from rig.vocab import ModelKind


def _tanks_config(model_class: str, args, seed: int, lower: float) -> TrainConfig:
    if model_class == NARX:
        return narx_tanks_config(args, seed, lower)
    return ss_config(args, seed, lower)


def _ensemble(model_class: str, segments, args, seed: int, dt: float) -> MedianEnsemble:
    lower = float(min(y.min() for _, y in segments)) - 1.0
    return MedianEnsemble(
        [
            train_segments(segments, _tanks_config(model_class, args, seed + i, lower), dt=dt)
            for i in range(args.members)
        ]
    )


def tanks_cv(args) -> None:
    """Est-only selection: the median ensemble's free-run RMSE on each held-out quarter of Est."""
    ue, ye, uv, yv, ts = load(args.csv)
    del uv, yv  # never read
    n = len(ye)
    edges = np.linspace(0, n, 5).astype(int)
    for model_class in args.classes:
        errors = []
        c0 = time.process_time()
        for i, (a, b) in enumerate(itertools.pairwise(edges)):
            train = [(ue[lo:hi], ye[lo:hi]) for lo, hi in ((0, a), (b, n)) if hi - lo > INIT]
            model = _ensemble(model_class, train, args, args.seeds[0] + 1000 * i, ts)
            errors.append(error_metrics(ye[a:b], free_run(model, ue[a:b], ye[a:b]), INIT)["rmse"])
        rms = float(np.sqrt(np.mean(np.square(errors))))
        print(
            f"Est 4-fold CV {model_class}: median of {args.members} {rms:.3f} V "
            f"(folds {' '.join(f'{e:.3f}' for e in errors)}), {time.process_time() - c0:.0f} s CPU",
            flush=True,
        )


def tanks(args) -> None:
    """Free-run test RMSE on Val of each class's ensemble, per seed; median and worst."""
    ue, ye, uv, yv, ts = load(args.csv)
    rows: dict[str, list[tuple[float, float]]] = {c: [] for c in args.classes}
    for seed in args.seeds:
        for model_class in args.classes:
            c0 = time.process_time()
            model = _ensemble(model_class, [(ue, ye)], args, seed, ts)
            cpu = time.process_time() - c0
            rmse = error_metrics(yv, free_run(model, uv, yv), INIT)["rmse"]
            rows[model_class].append((rmse, cpu))
            print(
                f"Cascaded Tanks seed {seed} {model_class:>4}: free-run test RMSE {rmse:.3f} V "
                f"(median of {args.members}), training {cpu:.1f} s CPU",
                flush=True,
            )
    for model_class, found in rows.items():
        values = [r for r, _ in found]
        print(
            f"Cascaded Tanks {model_class}: median {statistics.median(values):.3f} V, worst "
            f"{max(values):.3f} V over seeds {' '.join(map(str, args.seeds))}; training CPU "
            f"median {statistics.median(c for _, c in found):.1f} s; bar <= 0.30 V "
            f"{'met' if max(values) <= 0.30 else 'NOT met'} (worst seed)"
        )


def ss_rig_overrides(args) -> dict:
    """The ``--ss-rig-*`` settings that replace the recipe's ``ss`` ones (none by default)."""
    out: dict = {}
    if args.ss_rig_delays:
        out.update(na=args.ss_rig_delays[0], nb=args.ss_rig_delays[1])
    if args.ss_rig_encoder:
        out["encoder_hidden"] = args.ss_rig_encoder
    if args.ss_rig_horizons:
        out["horizons"] = tuple(args.ss_rig_horizons)
    return out


def run_class(records, model_class: str, seed: int, overrides: dict | None = None) -> dict:
    """:func:`robust_ident.run_case` for one model class of the robust recipe."""
    configs = {
        kind: default_config(
            kind,
            recipe=ROBUST,
            seed=seed,
            progress=False,
            model_class=model_class,
            **(overrides or {}),
        )
        for kind in ModelKind
    }
    result = identify(records, configs, baselines=False)
    out: dict = {
        "train_s": sum(result.seconds[k] for k in ModelKind if k in result.seconds),
        "train_cpu_s": sum(result.seconds.get(f"{k}_cpu", 0.0) for k in ModelKind),
        "cpu_by_kind": {
            k.value: result.seconds[f"{k}_cpu"] for k in ModelKind if f"{k}_cpu" in result.seconds
        },
        "model": result.combined["rnn"],
        "gate": ", ".join(f"{k}: {r.check}" for k, r in result.rejected.items()) or "pass",
        "criteria": {
            kind.value: result.models[kind]["rnn"].meta.get("criterion_rmse")
            for kind in (ModelKind.MPC, ModelKind.APC)
        },
    }
    coupled = result.combined["rnn"].coupled
    if coupled is not None:
        out["criteria"]["coupled"] = coupled.meta.get("criterion_rmse")
    for name in VALIDATIONS:
        ev = result.metrics[name]["rnn"]
        out[name] = {
            "one_p99": ev.one_step.p99_abs,
            "fit": ev.free_run.fit_percent,
            "free_p99": ev.free_run.p99_abs,
        }
    return out


#: The per-case entries that are not a validation's or suite family's figures.
NOT_FIGURES = {"unit", "oil_c", "seed", "class", "train_s", "train_cpu_s", "cpu_by_kind", "gate"}
NOT_FIGURES |= {"criteria", "passes", "experiments"}


def rig(args) -> None:
    rows = []
    for unit in args.units:
        for temp in args.temps:
            for seed in args.seeds:
                records = campaign(unit, temp, seed, args.cache)
                for model_class in args.classes:
                    case = {"unit": unit, "oil_c": temp, "seed": seed, "class": model_class}
                    extra = ss_rig_overrides(args) if model_class == SS else {}
                    case.update(run_class(records, model_class, seed, extra))
                    model = case.pop("model")
                    names = list(VALIDATIONS)
                    cells = " | ".join(
                        "/".join(_mark(k, case[v][k]) for k in BARS) for v in VALIDATIONS
                    )
                    held = ", ".join(f"{k} {v:.3f}" for k, v in case["criteria"].items())
                    by_kind = ", ".join(f"{k} {v:.0f}" for k, v in case["cpu_by_kind"].items())
                    print(
                        f"unit {unit} oil {temp:g} C seed {seed} {model_class:>4}: {cells} | "
                        f"gate {case['gate']} | train {case['train_cpu_s']:.1f} s CPU ({by_kind}), "
                        f"{case['train_s']:.1f} s wall | held-out free-run RMSE {held} bar",
                        flush=True,
                    )
                    if args.suite:
                        suite = suite_case(model, unit, temp)
                        case.update(suite)
                        names += list(suite)
                        print(suite_line(case, suite), flush=True)
                    case["passes"] = count_passes(case, names)
                    case["experiments"] = len(names)
                    rows.append(case)
    print("\none-step p99 / free-run fit % / free-run p99 per validation; * misses the bar")
    for model_class in args.classes:
        mine = [r for r in rows if r["class"] == model_class]
        print(
            f"\n{model_class}: {len(mine)} cases, gate passed in "
            f"{sum(r['gate'] == 'pass' for r in mine)}; experiments meeting every bar: "
            f"{sum(r['passes'] for r in mine)} of {sum(r['experiments'] for r in mine)}"
        )
        names = [k for k in mine[0] if k not in NOT_FIGURES]
        print_spread(mine, names, bar_s=60.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tanks", action="store_true", help="Cascaded Tanks")
    ap.add_argument("--rig", action="store_true", help="the rig's validations (and --suite)")
    ap.add_argument("--cv", action="store_true", help="with --tanks: Est-only CV (no Val)")
    ap.add_argument("--classes", nargs="+", choices=MODEL_CLASSES, default=list(MODEL_CLASSES))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--csv", type=Path, default=DATA)
    # Cascaded Tanks NARX settings: benchmarks/cascaded_tanks.py's recipe.
    ap.add_argument("--na", type=int, default=2)
    ap.add_argument("--nb", type=int, default=4)
    ap.add_argument("--hidden", type=int, default=3)
    ap.add_argument("--members", type=int, default=8, help="models in each median ensemble")
    add_ss_arguments(ap)  # the ss settings on Cascaded Tanks (chosen by --cv)
    ap.add_argument(
        "--ss-rig-delays", type=int, nargs=2, metavar=("NA", "NB"), help="rig ss encoder delays"
    )
    ap.add_argument("--ss-rig-encoder", type=int, help="rig ss encoder tanh units")
    ap.add_argument("--ss-rig-horizons", type=int, nargs="+", help="rig ss window horizons")
    ap.add_argument("--units", type=int, nargs="+", default=[0])
    ap.add_argument("--temps", type=float, nargs="+", default=[40.0])
    ap.add_argument("--cache", type=Path, help="directory keeping simulated campaigns (.npz)")
    ap.add_argument("--suite", action="store_true", help="with --rig: the suite's families")
    args = ap.parse_args()
    if not (args.tanks or args.rig):
        ap.error("choose --tanks and/or --rig")
    if args.tanks:
        tanks_cv(args) if args.cv else tanks(args)
    if args.rig:
        rig(args)


if __name__ == "__main__":
    main()
