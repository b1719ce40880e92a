"""The identification report: ``metrics.json``, ``report.md`` and figures like the paper's
Figs. 9-15."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from rig import __version__
from rig.ident.evaluation import Identified, model_for
from rig.ident.metrics import MODES, Metrics, metrics_document, rms_reduction
from rig.vocab import PAPER_ORDER, ModelKind, PresetName, RecordKind

#: The paper's figure number, title and reported one-step error for each data set (Sec. 5).
PAPER: dict[str, tuple[int, str, str]] = {
    PresetName.MPC_ID: (9, "Training result for MPC RNN model", "mostly within 0.2 bar"),
    PresetName.MPC_SLOW: (
        10,
        "Steady-state prediction performance of MPC RNN model",
        "0.2-0.3 bar",
    ),
    PresetName.MPC_STEP: (
        11,
        "Step response prediction performance of MPC RNN model",
        "0.2-0.3 bar",
    ),
    PresetName.APC_ID: (12, "Training result for APC RNN model", "about 0.3-0.4 bar"),
    PresetName.APC_SLOW: (
        13,
        "Steady-state prediction performance of APC RNN model",
        "0.2-0.3 bar",
    ),
    PresetName.APC_STEP: (
        14,
        "Step response prediction performance of APC RNN model",
        "0.2-0.3 bar",
    ),
    PresetName.COMBINED: (
        15,
        "Prediction performance of combined MPC-APC RNN models",
        "mostly within 0.3 bar",
    ),
}
LABELS = {
    "rnn": "RNN",
    "arx": "ARX",
    "hammerstein": "Hammerstein",
    "arx_oe": "ARX-OE",
    "hammerstein_oe": "Hammerstein-OE",
}


def write_metrics(metrics: Metrics, path: Path) -> Path:
    """``metrics`` as ``metrics.json`` (:func:`rig.ident.metrics.metrics_document`, sorted keys)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(metrics_document(metrics), indent=2, sort_keys=True) + "\n")
    return path


def _order(names) -> list[str]:
    known = [n for n in PAPER_ORDER if n in names]
    return known + sorted(n for n in names if n not in known)


def figure(result: Identified, name: str, path: Path) -> Path:
    """(a) measured P_eff with the RNN's one-step and free-run predictions, (b) their errors."""
    rec = next(r for r in result.records if r.name == name)
    preds = result.predictions[name]["rnn"]
    t = np.arange(rec.n) * rec.dt
    n0 = model_for(result, rec, "rnn").n0
    fig, (ax_a, ax_b) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    ax_a.plot(t, rec.p_eff, color="k", lw=1.2, label="measured (10 Hz low-pass)")
    ax_a.plot(t, preds["one_step"], color="tab:blue", lw=0.9, ls="--", label="RNN one-step-ahead")
    ax_a.plot(t, preds["free_run"], color="tab:red", lw=0.9, label="RNN free run")
    paper = result.min_rule_predictions.get(name)
    if paper is not None:
        ax_a.plot(
            t,
            paper["free_run"],
            color="tab:green",
            lw=0.8,
            alpha=0.8,
            label="Fig. 6 min-rule free run",
        )
    ax_a.set_ylabel("effective pressure (bar)")
    like = f": like the paper's Fig. {PAPER[name][0]}, {PAPER[name][1]}" if name in PAPER else ""
    ax_a.set_title(f"(a) {name}{like}", fontsize=9)
    ax_a.legend(fontsize=8, loc="best")
    ax_a.grid(alpha=0.3)
    sl = slice(n0, None)
    ax_b.plot(
        t[sl], (preds["one_step"] - rec.p_eff)[sl], color="tab:blue", lw=0.8, label="one-step error"
    )
    ax_b.plot(
        t[sl],
        (preds["free_run"] - rec.p_eff)[sl],
        color="tab:red",
        lw=0.8,
        alpha=0.8,
        label="free-run error",
    )
    if paper is not None:
        ax_b.plot(
            t[sl],
            (paper["free_run"] - rec.p_eff)[sl],
            color="tab:green",
            lw=0.7,
            alpha=0.7,
            label="Fig. 6 min-rule free-run error",
        )
    for level in (-0.3, 0.3):
        ax_b.axhline(level, color="gray", lw=0.6, ls=":")
    ax_b.set_ylabel("error (bar)")
    ax_b.set_xlabel("time (s)")
    ax_b.set_title("(b) prediction error (dotted: the paper's 0.3 bar)", fontsize=9)
    ax_b.legend(fontsize=8, loc="best")
    ax_b.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _fmt(x: float) -> str:
    return f"{x:.3f}" if abs(x) < 1e4 else f"{x:.3g}"


def write_report(result: Identified, out_dir: Path, title: str = "Identification report") -> Path:
    """``metrics.json``, one figure per data set and ``report.md`` in ``out_dir``."""
    out_dir = Path(out_dir)
    write_metrics(result.metrics, out_dir / "metrics.json")
    names = _order(result.metrics)
    lines = [
        f"# {title}",
        "",
        f"rig {__version__}. Pressures low-passed at 10 Hz (zero-phase) before training "
        "and evaluation, as in the paper. Errors in bar; one-step = series-parallel prediction "
        "from measured "
        "pressures (the paper's metric), free run = pure simulation from the inputs (the paper's "
        "limitation 1).",
        "",
    ]
    lines += [
        "## Models",
        "",
        "| model | delays (output/input) | hidden | training | seconds |",
        "|---|---|---|---|---|",
    ]
    coupled = result.combined["rnn"].coupled
    parts = [
        (f"{kind.upper()} RNN", result.models[kind]["rnn"], kind)
        for kind in (ModelKind.MPC, ModelKind.APC)
    ]
    if coupled is not None:
        parts.append(("coupled RNN (PCSV, SOL)", coupled, ModelKind.COMBINED))
    for label, m, key in parts:
        s = m.structure
        lines.append(
            f"| {label} | {s.na} / {s.nb} | {m.hidden} | {m.meta.get('mode')} LM on "
            f"{m.meta.get('trained_on')} | {result.seconds.get(key, float('nan')):.1f} |"
        )
    if coupled is not None:
        lines += [
            "",
            "The combined RNN is the coupled network on both duties, trained on combined-id (both "
            "duties "
            "varying, beyond the paper) from the APC network as a start, wherever both duties "
            "move; while "
            "SOL has been held at 100 % or PCSV at 10 % over the whole input delay line (where "
            "the MPC and "
            "APC RNNs were identified) the paper's Fig. 6 combination, min(APC(SOL), MPC(PCSV)), "
            "predicts. "
            "The min-rule alone is reported beside it below: it cannot know that the clutch fills "
            "more "
            "slowly and its reducing valve leaves its stop later when the supply is below the "
            "PCSV 10 % "
            "level the APC model was trained at.",
        ]
    if result.rejected:
        lines += ["", "## Rejected by the acceptance checks", ""]
        lines += [f"- {kind}: {r.check}: {r.reason}" for kind, r in result.rejected.items()]
    lines += [
        "",
        "## The paper's table beside ours (RNN)",
        "",
        "| data set | paper (one-step) | one-step p99 / max | free-run RMSE / max / fit % |",
        "|---|---|---|---|",
    ]
    for name in names:
        paper = PAPER[name][2] if name in PAPER else "-"
        one, free = result.metrics[name]["rnn"].one_step, result.metrics[name]["rnn"].free_run
        lines.append(
            f"| {name} | {paper} | {_fmt(one.p99_abs)} / {_fmt(one.max_abs)} | "
            f"{_fmt(free.rmse)} / {_fmt(free.max_abs)} / {free.fit_percent:.1f} |"
        )
    if result.min_rule_metrics:
        lines += [
            "",
            "## The paper's Fig. 6 min-rule beside the combined RNN (coupled part)",
            "",
            "Both on every data set with inputs PCSV and SOL duty, as the observer runs the "
            "combined model.",
            "",
            "| data set | model | one-step p99 / max | free-run RMSE / max / fit % |",
            "|---|---|---|---|",
        ]
        for name in _order(result.min_rule_metrics):
            rows = (
                ("combined RNN", result.combined_metrics[name]),
                ("Fig. 6 min-rule", result.min_rule_metrics[name]),
            )
            for label, ev in rows:
                one, free = ev.one_step, ev.free_run
                lines.append(
                    f"| {name} | {label} | {_fmt(one.p99_abs)} / {_fmt(one.max_abs)} | "
                    f"{_fmt(free.rmse)} / {_fmt(free.max_abs)} / {free.fit_percent:.1f} |"
                )
    families = [f for f in LABELS if f in result.models[ModelKind.MPC]]
    lines += [
        "",
        "## All models",
        "",
        "| data set | model | mode | RMSE | max | p99 | fit % |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in names:
        for family in families:
            for mode in MODES:
                m = result.metrics[name][family][mode]
                lines.append(
                    f"| {name} | {LABELS[family]} | {mode} | {_fmt(m.rmse)} | {_fmt(m.max_abs)} | "
                    f"{_fmt(m.p99_abs)} | {m.fit_percent:.1f} |"
                )
    if len(families) == len(LABELS):
        apc_validations = {
            r.name for r in result.records if r.kind == RecordKind.APC and not r.is_training
        }
        apc_val = [n for n in names if n in apc_validations]
        lines += [
            "",
            "## RMS reduction of the RNN against the baselines (APC validations)",
            "",
            "The paper's earlier result (Hahn et al. 2003, APC): 64 % against a linear model, 18 "
            "% against "
            "Hammerstein.",
            "",
            "**The free-run rows are the meaningful comparison.** One step ahead, the comparison "
            "with ARX "
            "says little on these data: the 10 Hz low-pass is zero-phase (forwards and "
            "backwards), so each "
            "filtered sample already contains information from the samples after it, and at 10 ms "
            "steps "
            "(5 samples per period of the 10 Hz cut-off) the next filtered sample is almost a "
            "linear "
            "extrapolation of the last ones. A least-squares ARX model learns that extrapolation "
            "from its "
            "output lags and predicts one step with a tiny error without modelling the valve at "
            "all; the "
            "same model fails as soon as it runs from the inputs alone (free run), which is what "
            "a virtual "
            "sensor must do. The one-step rows are kept, unedited, for completeness.",
            "",
            "In free run the least-squares ARX and Hammerstein models themselves diverge to the "
            "output "
            "limits on the APC sets, so a reduction against them only says they are unstable in "
            "simulation. ARX-OE and Hammerstein-OE are the same structures with the linear part "
            "refitted "
            "on the free-run (output) error, starting from the stable least-squares FIR part: "
            "linear "
            "models that do simulate, and the fair free-run baselines.",
            "",
            "| data set | mode | vs ARX | vs Hammerstein | vs ARX-OE | vs Hammerstein-OE |",
            "|---|---|---|---|---|---|",
        ]
        for name in apc_val:
            for mode in MODES:
                r = {f: result.metrics[name][f][mode].rmse for f in families}
                lines.append(
                    f"| {name} | {mode} | "
                    + " | ".join(f"{rms_reduction(r['rnn'], r[f]):.1f} %" for f in families[1:])
                    + " |"
                )
    lines += ["", "## Figures", ""]
    for name in names:
        file = f"fig{PAPER[name][0]:02d}_{name}.png" if name in PAPER else f"fig_{name}.png"
        figure(result, name, out_dir / file)
        lines += [f"![{name}]({file})", ""]
    path = out_dir / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
