"""The fleet report: histograms across units, the worst units, parameter sensitivity, the verdict.

Per unit, model and temperature the report takes the unit's worst experiment: its largest
one-step p99 error and its lowest free-run fit. ``report.md`` states on what share of units
the model meets one-step p99 <= :data:`P99_BAR_BAR` on every experiment, on what share it
meets every bar of the identification issue (:data:`rig.suite.run.BARS`) on every experiment,
and for ``identify`` tasks on what share the quality gate passed; ``summary.json`` holds the
same figures as numbers.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pyarrow as pa
from scipy.stats import spearmanr

from rig.suite.run import BARS
from rig.vocab import PresetName

#: The identification issue's bars: one-step p99 (bar) on every experiment, and the free-run
#: fit (%) on validation 5 (the ``combined`` preset).
P99_BAR_BAR = 0.2
FIT_BAR_PERCENT = 90.0
VALIDATION_5 = PresetName.COMBINED.value
WORST = 5


def per_unit(results: pa.Table):
    """``(model, temp) -> DataFrame`` indexed by unit: worst one-step p99, worst free-run fit,
    and the free-run fit on validation 5 (NaN without it)."""
    df = results.to_pandas()
    out = {}
    for (model, temp), group in df.groupby(["model", "oil_temp_c"], sort=True):
        agg = group.groupby("unit").agg(
            p99=("one_step_p99_abs", "max"),
            fit=("free_run_fit_percent", "min"),
            free_p99=("free_run_p99_abs", "max"),
            free_max=("free_run_max_abs", "max"),
            gate=("gate", "first"),
            task=("task", "first"),
        )
        val5 = group[group["experiment"] == VALIDATION_5].set_index("unit")
        agg["fit_val5"] = val5["free_run_fit_percent"].reindex(agg.index)
        out[(model, float(temp))] = agg
    return out


def _histogram(agg, model: str, temp: float, path: Path) -> Path:
    fig, (ax_p, ax_f) = plt.subplots(1, 2, figsize=(10, 3.6))
    ax_p.hist(agg["p99"], bins=min(40, max(5, len(agg) // 5)), color="tab:blue")
    ax_p.axvline(P99_BAR_BAR, color="k", ls="--", lw=0.8, label=f"bar {P99_BAR_BAR} bar")
    ax_p.set_xlabel("worst one-step p99 |error| over the experiments (bar)")
    ax_p.set_ylabel("units")
    ax_p.legend(fontsize=8)
    ax_f.hist(agg["fit"], bins=min(40, max(5, len(agg) // 5)), color="tab:red")
    ax_f.set_xlabel("worst free-run fit over the experiments (%)")
    fig.suptitle(f"{model} at {temp:g} C: {len(agg)} units", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _spearman(x: np.ndarray, y: np.ndarray) -> float:
    if len(x) < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan")
    return float(spearmanr(x, y).statistic)


def write_report(results: pa.Table, units: pa.Table, out_dir: Path, title: str) -> Path:
    """``report.md``, ``summary.json`` and ``hist_MODEL_TEMP.png`` in ``out_dir``."""
    out_dir = Path(out_dir)
    params = units.to_pandas().set_index("unit")
    names = [c for c in params.columns]
    lines = [f"# {title}", ""]
    summary: dict[str, dict] = {}
    for (model, temp), agg in per_unit(results).items():
        label = f"{model} @ {temp:g} C"
        meets = float((agg["p99"] <= P99_BAR_BAR).mean() * 100.0)
        every_bar = (
            (agg["p99"] <= BARS["one_step_p99"])
            & (agg["fit"] >= BARS["free_run_fit"])
            & (agg["free_p99"] <= BARS["free_run_p99"])
        )
        meets_all = float(every_bar.mean() * 100.0)
        gate_passed = float((agg["gate"] == "").mean() * 100.0)
        png = _histogram(agg, model, temp, out_dir / f"hist_{model}_{temp:g}C.png")
        sens = {
            n: _spearman(params.loc[agg.index, n].to_numpy(), agg["p99"].to_numpy()) for n in names
        }
        sens_fit = {
            n: _spearman(params.loc[agg.index, n].to_numpy(), agg["fit"].to_numpy()) for n in names
        }
        worst = agg.sort_values("p99", ascending=False).head(WORST)
        has_val5 = bool(agg["fit_val5"].notna().all())
        fit_ok = float((agg["fit_val5"] >= FIT_BAR_PERCENT).mean() * 100.0) if has_val5 else None
        both = (
            float(((agg["p99"] <= P99_BAR_BAR) & (agg["fit_val5"] >= FIT_BAR_PERCENT)).mean() * 100)
            if has_val5
            else None
        )
        summary[label] = {
            "meets_val5_fit_percent": fit_ok,
            "meets_both_percent": both,
            "units": len(agg),
            "meets_one_step_p99_percent": meets,
            "meets_every_bar_percent": meets_all,
            "gate_passed_percent": gate_passed,
            "free_run_p99_max": float(agg["free_p99"].max()),
            "one_step_p99_median": float(agg["p99"].median()),
            "one_step_p99_max": float(agg["p99"].max()),
            "free_run_fit_median": float(agg["fit"].median()),
            "free_run_fit_min": float(agg["fit"].min()),
            "spearman_p99": sens,
            "spearman_fit": sens_fit,
            "worst_units": [int(u) for u in worst.index],
        }
        lines += [
            f"## {label}",
            "",
            f"**The {model} model meets one-step p99 <= {P99_BAR_BAR} bar on every experiment "
            f"on {meets:.1f} % of {len(agg)} units** at {temp:g} C (worst p99 per unit: median "
            f"{agg['p99'].median():.3f}, max {agg['p99'].max():.3f} bar; worst free-run fit: "
            f"median {agg['fit'].median():.1f} %, min {agg['fit'].min():.1f} %).",
            "",
            f"Every bar of the identification issue on every experiment (one-step p99 <= "
            f"{BARS['one_step_p99']:g} bar, free-run fit >= {BARS['free_run_fit']:g} %, "
            f"free-run p99 <= {BARS['free_run_p99']:g} bar): **{meets_all:.1f} % of units**"
            + (
                f"; the quality gate passed every network on {gate_passed:.1f} % of units."
                if (agg["task"] == "identify").any()
                else "."
            ),
            "",
            *(
                [
                    f"Validation 5 free-run fit >= {FIT_BAR_PERCENT:g} %: {fit_ok:.1f} % of units; "
                    f"both bars: {both:.1f} % of units.",
                    "",
                ]
                if has_val5
                else []
            ),
            f"![histograms]({png.name})",
            "",
        ]
        if names:
            ranked = sorted(names, key=lambda n: -abs(sens[n]) if math.isfinite(sens[n]) else 0)
            lines += [
                "Sensitivity (Spearman rank correlation with the unit's worst one-step p99 and "
                "worst free-run fit):",
                "",
                "| parameter | rho (p99) | rho (fit) |",
                "|---|---|---|",
                *(f"| {n} | {sens[n]:+.3f} | {sens_fit[n]:+.3f} |" for n in ranked),
                "",
            ]
        lines += [
            f"Worst {len(worst)} units (by one-step p99):",
            "",
            "| unit | p99 (bar) | fit (%) | " + " | ".join(names) + " |",
            "|---|---|---|" + "---|" * len(names),
        ]
        for unit, row in worst.iterrows():
            values = " | ".join(f"{params.loc[unit, n]:.5g}" for n in names)
            lines.append(f"| {unit} | {row['p99']:.3f} | {row['fit']:.1f} | {values} |")
        lines.append("")
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
    path = out_dir / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
