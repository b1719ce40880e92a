"""The combined model's one-step prediction uses the measured pressure while the MPC level limits."""

from __future__ import annotations

import pytest

from rig import MODELS_DIR
from rig.ident import error_metrics, load_model
from rig.ident.pipeline import simulate_campaign


@pytest.fixture(scope="module")
def combined():
    return load_model(MODELS_DIR / "combined.npz")


@pytest.mark.parametrize("preset", ["mpc-slow", "apc-slow"])
def test_one_step_at_saturation_follows_the_measurement(combined, preset):
    """On an MPC set (SOL 100 %) and an APC set the clutch sits at the supply-set level for long
    stretches: the combined one-step prediction must track it (measured p99: mpc-slow 0.05, apc-slow
    0.24-0.26 bar against 1.2 bar before), not drift with the MPC part's free run."""
    (record,) = simulate_campaign(seed=321, presets=(preset,))
    y = record.p_eff
    one = combined.predict(record.inputs("combined"), y)
    assert error_metrics(y, one, combined.n0)["p99_abs"] <= 0.3


def test_predictor_starts_at_the_measured_level(combined):
    """The first prediction after the delay lines fill is near the measured steady pressure."""
    p = combined.predictor()
    for _ in range(combined.n0 + 1):
        p.push((10.0, 100.0), 7.40)
    assert p.predict_next() == pytest.approx(7.40, abs=0.15)
