"""The shipped models in models/ against freshly simulated validation experiments.

A check of the shipped artefacts, not a test: its figures belong to the exact weights in
models/ (``rig identify --simulate -o models``, seed 0), so retraining may move them and
the test suite stays free of them. The five validation presets are simulated again with
other noise seeds (campaign seed 1000) and every bar the shipped models are documented to
meet is printed with its measured value:

- one-step p99 <= 0.2 bar on all five validations, for the RNNs and for the combined
  model the observer runs;
- free-run RMS reduction against ARX and Hammerstein, least squares and output error
  (the paper's 64 % / 18 %), on the APC validations;
- the combined model no worse than the paper's min-rule on every validation;
- validation 5's free run at its measured level (fit >= 85 %, max <= 1.6 bar).

Exits 1 if any bar fails.

    python benchmarks/shipped_models.py
"""

from __future__ import annotations

import sys

from rig import MODELS_DIR
from rig.ident import CombinedModel, load_model
from rig.ident.metrics import rms_reduction
from rig.ident.pipeline import FAMILIES, Identified, evaluate, simulate_campaign

VALIDATIONS = ("mpc-slow", "mpc-step", "apc-slow", "apc-step", "combined")


def shipped_identified() -> Identified:
    models = {
        kind: {
            "rnn": load_model(MODELS_DIR / f"{kind}.npz"),
            **{f: load_model(MODELS_DIR / "baselines" / f"{kind}_{f}.npz") for f in FAMILIES[1:]},
        }
        for kind in ("mpc", "apc")
    }
    shipped = load_model(MODELS_DIR / "combined.npz")
    if not isinstance(shipped, CombinedModel) or shipped.coupled is None:
        raise SystemExit(f"{MODELS_DIR / 'combined.npz'}: not a combined model with a coupled part")
    combined = {f: CombinedModel(models["mpc"][f], models["apc"][f]) for f in models["mpc"]}
    combined["rnn"] = shipped
    result = Identified(models, combined, {}, simulate_campaign(seed=1000, presets=VALIDATIONS))
    evaluate(result)
    return result


def checks(result: Identified) -> list[tuple[str, float, str, bool]]:
    """``(what, measured, bar, met)`` for every documented bar."""
    metrics = result.metrics
    rows = []
    for name in VALIDATIONS:
        p99 = metrics[name]["rnn"]["one_step"]["p99_abs"]
        rows.append((f"{name}: RNN one-step p99 (bar)", p99, "<= 0.2", p99 <= 0.2))
        ours, paper = result.combined_metrics[name], result.min_rule_metrics[name]
        p99 = ours["one_step"]["p99_abs"]
        rows.append((f"{name}: combined one-step p99 (bar)", p99, "<= 0.2", p99 <= 0.2))
        for mode in ("one_step", "free_run"):
            gap = ours[mode]["rmse"] - paper[mode]["rmse"]
            rows.append(
                (f"{name}: combined - min-rule {mode} RMSE (bar)", gap, "<= 0", gap <= 1e-9)
            )
    for name in ("apc-slow", "apc-step"):
        rmse = {f: metrics[name][f]["free_run"]["rmse"] for f in metrics[name]}
        for base, bar in (
            ("arx", 64.0),
            ("hammerstein", 18.0),
            ("arx_oe", 64.0),
            ("hammerstein_oe", 18.0),
        ):
            cut = rms_reduction(rmse["rnn"], rmse[base])
            rows.append(
                (f"{name}: free-run RMS reduction vs {base} (%)", cut, f">= {bar:g}", cut >= bar)
            )
    free = metrics["combined"]["rnn"]["free_run"]
    rows.append(
        ("combined: free-run fit (%)", free["fit_percent"], ">= 85", free["fit_percent"] >= 85.0)
    )
    rows.append(("combined: free-run max (bar)", free["max_abs"], "<= 1.6", free["max_abs"] <= 1.6))
    return rows


def main() -> int:
    rows = checks(shipped_identified())
    width = max(len(what) for what, *_ in rows)
    for what, value, bar, met in rows:
        print(f"{what:<{width}}  {value:9.3f}  {bar:>7}  {'ok' if met else 'FAIL'}")
    failed = sum(not met for *_, met in rows)
    print(f"{len(rows) - failed} of {len(rows)} bars met")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
