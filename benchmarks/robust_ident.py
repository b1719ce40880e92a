"""Identification across units, oil temperatures and seeds: the paper recipe against the robust.

Each case is one unit (``0`` the default parameters, ``k >= 1`` the production band's draw k,
rig.suite.units), one oil temperature and one seed: the campaign's eleven presets run offline
through the plant (experiment i seeded seed + i), then ``rig.ident.pipeline.identify`` trains
the MPC, APC and coupled RNNs from scratch with each recipe (training seed = campaign seed;
each recipe takes its own training sets) and evaluates them. Per case and recipe it prints,
on validations 1-5, the one-step p99, the free-run fit and the free-run p99 (validation 5: the
combined model), the quality gate's verdict and the training time of all networks (wall and
CPU, the recipes side by side in one run); with ``--suite`` also the combined model on the
generalization suite's seven families at their held-out seeds, on the same unit and oil
(rig.suite.run's simulation and scoring); then the median and the worst of each figure over
all cases, never the best run.

    .venv/bin/python benchmarks/robust_ident.py --units 0 1 2 --temps 40 --seeds 0
    .venv/bin/python benchmarks/robust_ident.py --units 0 --temps -20 40 90 --seeds 0 1 2 3 4

``--cache DIR`` keeps each simulated campaign as ``.npz`` (arrays only) for the next run.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from rig.ident.dataset import Record, record_from_arrays
from rig.ident.pipeline import identify
from rig.ident.recipe import RECIPES, default_config
from rig.plant import PlantParams, simulate
from rig.profiles import PRESETS, build_profile
from rig.suite.units import draw_unit
from rig.vocab import CAMPAIGN_ORDER, ModelKind, PresetName

VALIDATIONS = (
    PresetName.MPC_SLOW,
    PresetName.MPC_STEP,
    PresetName.APC_SLOW,
    PresetName.APC_STEP,
    PresetName.COMBINED,
)
#: Issue 11's bars: one-step p99 (bar), free-run fit (%), free-run p99 (bar).
BARS = {"one_p99": 0.15, "fit": 92.0, "free_p99": 0.5}


def unit_params(unit: int) -> PlantParams:
    """Unit 0: the shipped parameters; unit k: the production band's draw k (rig.suite.units)."""
    return draw_unit(unit).params


def campaign(unit: int, oil_temp_c: float, seed: int, cache: Path | None) -> list[Record]:
    """The campaign's presets on ``unit`` at ``oil_temp_c``, low-passed at 10 Hz like
    `rig identify`."""
    name = f"c{len(CAMPAIGN_ORDER)}_{unit}_{oil_temp_c:g}_{seed}.npz"
    path = None if cache is None else cache / name
    fields = ("pcsv_duty", "sol_duty", "p_eff", "p_line")
    if path is not None and path.is_file():
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in data.files}
    else:
        arrays = {}
        params = unit_params(unit)
        for i, name in enumerate(CAMPAIGN_ORDER):
            sim = simulate(build_profile(name), params=params, oil_temp_c=oil_temp_c, seed=seed + i)
            arrays.update({f"{name}|{f}": getattr(sim, f) for f in fields})
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            np.savez(path, **arrays)
    records = []
    for name in CAMPAIGN_ORDER:
        rec = record_from_arrays(
            name, *(arrays[f"{name}|{f}"] for f in fields), kind=PRESETS[name].kind, cutoff_hz=10.0
        )
        rec.meta["oil_temp_c"] = float(oil_temp_c)
        records.append(rec)
    return records


def run_case(records: list[Record], recipe: str, seed: int) -> dict:
    """One identification from scratch; the figures of every validation."""
    configs = {
        kind: default_config(kind, recipe=recipe, seed=seed, progress=False) for kind in ModelKind
    }
    result = identify(records, configs, baselines=False)
    out: dict = {
        "train_s": sum(result.seconds[k] for k in ModelKind if k in result.seconds),
        "train_cpu_s": sum(result.seconds.get(f"{k}_cpu", 0.0) for k in ModelKind),
        "cpu_s": {k.value: result.seconds.get(f"{k}_cpu", 0.0) for k in ModelKind},
        "model": result.combined["rnn"],
        "gate": ", ".join(f"{k}: {r.check}" for k, r in result.rejected.items()) or "pass",
    }
    for name in VALIDATIONS:
        ev = result.metrics[name]["rnn"]
        out[name] = {
            "one_p99": ev.one_step.p99_abs,
            "fit": ev.free_run.fit_percent,
            "free_p99": ev.free_run.p99_abs,
        }
    return out


def suite_case(model, unit: int, oil_temp_c: float) -> dict:
    """The combined model on every suite family, simulated and scored as ``rig.suite`` does."""
    from rig.suite.families import FAMILIES
    from rig.suite.run import _score, _simulate, noise_seed

    out = {}
    for family in FAMILIES.values():
        profile = family.profile()
        sim = _simulate(
            profile,
            draw_unit(unit),
            oil_temp_c,
            noise_seed(int(profile.meta["seed"]), unit, oil_temp_c),
        )
        ev = _score(model, family, sim, 10.0)
        out[family.name] = {
            "one_p99": ev.one_step.p99_abs,
            "fit": ev.free_run.fit_percent,
            "free_p99": ev.free_run.p99_abs,
        }
    return out


def _mark(key: str, value: float) -> str:
    ok = value >= BARS[key] if key == "fit" else value <= BARS[key]
    return f"{value:.3f}" if ok else f"{value:.3f}*"


def suite_line(case: dict, names) -> str:
    """The suite families' figures of one case, one line, ``*`` where a bar is missed."""
    return "    suite: " + " | ".join(
        f"{n} " + "/".join(_mark(k, case[n][k]) for k in BARS) for n in names
    )


def count_passes(case: dict, names) -> int:
    """How many of the experiments ``names`` meet every bar in ``case``."""
    return sum(all(_mark(k, case[n][k])[-1] != "*" for k in BARS) for n in names)


def print_spread(rows: list[dict], names, bar_s: float | None = None) -> None:
    """Median and worst of every figure of ``names`` over ``rows``, then training times."""
    for v in names:
        parts = []
        for k in BARS:
            vals = [r[v][k] for r in rows]
            worst = min(vals) if k == "fit" else max(vals)
            parts.append(f"{k} median {statistics.median(vals):.3f} worst {worst:.3f}")
        print(f"  {v:>9}: " + "; ".join(parts))
    for key, label in (("train_s", "wall"), ("train_cpu_s", "CPU")):
        times = [r[key] for r in rows]
        bar = "" if bar_s is None else f" (bar {bar_s:g} s)"
        print(
            f"  training ({label}): median {statistics.median(times):.1f} s, "
            f"worst {max(times):.1f} s{bar}"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--units", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--temps", type=float, nargs="+", default=[40.0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--recipes", nargs="+", choices=RECIPES, default=list(RECIPES))
    ap.add_argument("--cache", type=Path, help="directory keeping simulated campaigns (.npz)")
    ap.add_argument("--json", type=Path, help="write every figure here")
    ap.add_argument("--suite", action="store_true", help="also score the suite's families")
    args = ap.parse_args()

    rows = []
    for unit in args.units:
        for temp in args.temps:
            for seed in args.seeds:
                t0 = time.perf_counter()
                records = campaign(unit, temp, seed, args.cache)
                sim_s = time.perf_counter() - t0
                for recipe in args.recipes:
                    case = {"unit": unit, "oil_c": temp, "seed": seed, "recipe": recipe}
                    case.update(run_case(records, recipe, seed))
                    model = case.pop("model")
                    names = list(VALIDATIONS)
                    if args.suite:
                        suite = suite_case(model, unit, temp)
                        case.update(suite)
                        names += list(suite)
                    rows.append(case)
                    cells = " | ".join(
                        "/".join(_mark(k, case[v][k]) for k in BARS) for v in VALIDATIONS
                    )
                    print(
                        f"unit {unit} oil {temp:g} C seed {seed} {recipe:>6}: {cells} | "
                        f"gate {case['gate']} | train {case['train_s']:.1f} s wall, "
                        f"{case['train_cpu_s']:.1f} s CPU ("
                        + ", ".join(f"{k} {v:.0f}" for k, v in case["cpu_s"].items())
                        + f"; campaign {sim_s:.0f} s)",
                        flush=True,
                    )
                    if args.suite:
                        print(suite_line(case, suite), flush=True)
                    case["passes"] = count_passes(case, names)
                    case["experiments"] = len(names)
    print("\none-step p99 / free-run fit % / free-run p99 per validation; * misses the bar")
    for recipe in args.recipes:
        mine = [r for r in rows if r["recipe"] == recipe]
        if not mine:
            continue
        print(
            f"\n{recipe}: {len(mine)} cases, gate passed in "
            f"{sum(r['gate'] == 'pass' for r in mine)}"
        )
        names = [k for k in mine[0] if isinstance(mine[0][k], dict) and "fit" in mine[0][k]]
        passes = sum(r["passes"] for r in mine)
        total = sum(r["experiments"] for r in mine)
        print(f"  experiments meeting every bar: {passes} of {total}")
        print_spread(mine, names)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    sys.stdout.flush()


if __name__ == "__main__":
    main()
