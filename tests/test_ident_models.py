"""The shipped models in models/ against freshly simulated validation experiments.

The models come from ``rig identify --simulate -o models`` (seed 0); here the five
validation presets are simulated again with other noise seeds. Issue 4's bars that
the models meet are asserted as such (one-step p99 <= 0.2 bar on all five
validations, for the MPC and APC RNNs and for the combined model the observer runs
on every experiment). The combined model (the coupled part, with the paper's
min-rule while a duty is held at its MPC or APC value) must be at least as good as
the paper's min-rule alone on every validation. For the combined free run on
validation 5, whose bars (fit >= 90 %, max <= 0.5 bar) are met only in fit
(measured at campaign seed 0: fit 90.1 %, max 1.25 bar; the min-rule 88.9 %, 1.39 bar;
see docs/benchmarks.md), the test guards the measured level against regressions.
"""

import pytest

from rig import MODELS_DIR
from rig.ident import CombinedModel, load_model
from rig.ident.metrics import rms_reduction
from rig.ident.pipeline import FAMILIES, Identified, evaluate, simulate_campaign

VALIDATIONS = ("mpc-slow", "mpc-step", "apc-slow", "apc-step", "combined")


@pytest.fixture(scope="module")
def identified():
    models = {
        kind: {
            "rnn": load_model(MODELS_DIR / f"{kind}.npz"),
            **{f: load_model(MODELS_DIR / "baselines" / f"{kind}_{f}.npz") for f in FAMILIES[1:]},
        }
        for kind in ("mpc", "apc")
    }
    shipped = load_model(MODELS_DIR / "combined.npz")
    assert isinstance(shipped, CombinedModel) and shipped.coupled is not None
    combined = {f: CombinedModel(models["mpc"][f], models["apc"][f]) for f in models["mpc"]}
    combined["rnn"] = shipped
    result = Identified(models, combined, {}, simulate_campaign(seed=1000, presets=VALIDATIONS))
    evaluate(result)
    return result


@pytest.fixture(scope="module")
def metrics(identified):
    return identified.metrics


@pytest.mark.parametrize("name", VALIDATIONS)
def test_one_step_p99_within_0_2_bar(metrics, name):
    assert metrics[name]["rnn"]["one_step"]["p99_abs"] <= 0.2


@pytest.mark.parametrize("name", ["apc-slow", "apc-step"])
def test_free_run_rms_reduction_against_baselines(metrics, name):
    m = {f: metrics[name][f]["free_run"]["rmse"] for f in ("rnn", "arx", "hammerstein")}
    assert rms_reduction(m["rnn"], m["arx"]) >= 64.0
    assert rms_reduction(m["rnn"], m["hammerstein"]) >= 18.0


@pytest.mark.parametrize("name", ["apc-slow", "apc-step"])
def test_free_run_rms_reduction_against_output_error_baselines(metrics, name):
    """The least-squares baselines diverge in free run; the paper's 64 % / 18 % also hold against
    the same structures refitted on free-run error, which do simulate."""
    m = {f: metrics[name][f]["free_run"]["rmse"] for f in ("rnn", "arx_oe", "hammerstein_oe")}
    assert (
        m["arx_oe"] < 2.0 and m["hammerstein_oe"] < 2.0
    )  # they simulate (diverged ones sit at ~6.6 bar)
    assert rms_reduction(m["rnn"], m["arx_oe"]) >= 64.0
    assert rms_reduction(m["rnn"], m["hammerstein_oe"]) >= 18.0


def test_combined_free_run_holds_its_measured_level(metrics):
    free = metrics["combined"]["rnn"]["free_run"]
    assert free["fit_percent"] >= 85.0
    assert free["max_abs"] <= 1.6


@pytest.mark.parametrize("name", VALIDATIONS)
def test_combined_model_on_every_validation(identified, name):
    """The observer runs the combined model on every experiment: within the one-step bar, and no
    worse than the paper's min-rule, one step ahead and in free run."""
    ours, paper = identified.combined_metrics[name], identified.min_rule_metrics[name]
    assert ours["one_step"]["p99_abs"] <= 0.2
    assert ours["one_step"]["rmse"] <= paper["one_step"]["rmse"] + 1e-9
    assert ours["free_run"]["rmse"] <= paper["free_run"]["rmse"] + 1e-9
