"""The observer's compiled predictor computes what the combined model's own predictor does."""

from __future__ import annotations

import numpy as np
import pytest

from rig import MODELS_DIR
from rig.ident import CombinedModel, DelayStructure, NarxModel, Normalisation, load_model
from rig.ident.combined import CoupledPredictor, MinRulePredictor
from rig.observer.kernel import (
    CompiledCoupledPredictor,
    CompiledMinRulePredictor,
    compiled_predictor,
)
from rig.profiles.presets import PCSV_HOLD, SOL_HOLD


def narx(seed: int, na: int, nb: int, n_u: int, y_mean: float, limits=None) -> NarxModel:
    rng = np.random.default_rng(seed)
    s = DelayStructure(na, nb, 1, n_u)
    norm = Normalisation(np.full(n_u, 40.0), np.full(n_u, 20.0), y_mean, 2.0)
    return NarxModel(
        s,
        norm,
        0.01,
        rng.normal(0, 0.3, (5, s.d)),
        rng.normal(0, 0.1, 5),
        rng.normal(0, 0.5, 5),
        0.2,
        output_limits=limits,
    )


def sequence(n: int = 1500, seed: int = 0):
    """Duties that move together, then hold SOL at 100 %, move, hold PCSV at 10 %, with gaps."""
    rng = np.random.default_rng(seed)
    k = np.arange(n)
    pcsv = np.clip(20 + 8 * np.sin(k / 37) + rng.normal(0, 1, n), 10, 30)
    sol = np.clip(60 + 35 * np.sin(k / 23), 0, 100)
    sol[300:600] = SOL_HOLD
    pcsv[900:1200] = PCSV_HOLD
    y = 3 + 2.5 * np.sin(k / 29) + rng.normal(0, 0.05, n)
    return np.column_stack([pcsv, sol]), y


def run(predictor, u, y, resets=(700,), calls="both"):
    """Push every step; record readiness and the predictions the observer asks for."""
    out = []
    for k in range(len(y)):
        if k in resets:
            predictor.reset()
        predictor.push(u[k], y[k])
        if not predictor.ready:
            out.append((np.nan, np.nan))
            continue
        pred = predictor.predict_next() if calls in ("both", "predict") else np.nan
        sim = predictor.simulate_next() if calls in ("both", "simulate") else np.nan
        out.append((pred, sim))
    return np.array(out)


MODELS = {
    "min-rule": CombinedModel(narx(1, 4, 3, 1, 7.0, (-2.0, 9.0)), narx(2, 3, 2, 1, 3.0)),
    "coupled": CombinedModel(
        narx(1, 4, 3, 1, 7.0), narx(2, 3, 2, 1, 3.0), coupled=narx(3, 3, 2, 2, 3.0, (-2.0, 9.0))
    ),
}


@pytest.mark.parametrize("calls", ["both", "predict", "simulate"])
@pytest.mark.parametrize("name", sorted(MODELS))
def test_compiled_predictor_matches_the_reference(name, calls):
    model = MODELS[name]
    u, y = sequence()
    reference = (MinRulePredictor if model.coupled is None else CoupledPredictor)(model)
    compiled = compiled_predictor(model)
    assert isinstance(
        compiled, CompiledMinRulePredictor if model.coupled is None else CompiledCoupledPredictor
    )
    expected, got = run(reference, u, y, calls=calls), run(compiled, u, y, calls=calls)
    assert np.array_equal(np.isnan(expected), np.isnan(got))
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12, equal_nan=True)


def test_compiled_predictor_matches_the_shipped_model():
    model = load_model(MODELS_DIR / "combined.npz")
    u, y = sequence(seed=3)
    y = 4 + 2 * np.sin(np.arange(len(y)) / 29)
    np.testing.assert_allclose(
        run(compiled_predictor(model), u, y),
        run(model.predictor(), u, y),
        rtol=0,
        atol=1e-12,
        equal_nan=True,
    )


def test_other_families_keep_their_own_predictor():
    from rig.ident import fit_arx

    rng = np.random.default_rng(0)
    arx = fit_arx(rng.uniform(0, 100, 300), rng.normal(0, 1, 300), 2, 1)
    assert compiled_predictor(CombinedModel(arx, arx)) is None
    assert compiled_predictor(arx) is None


def test_the_kernels_are_compiled_when_the_predictor_is_made_and_its_state_is_untouched():
    from rig.observer import kernel

    for name, model in MODELS.items():
        predictor = compiled_predictor(model)
        roots = (kernel.mr_push,) if name == "min-rule" else (kernel.cp_push, kernel.cp_simulate)
        assert all(root.signatures for root in roots)
        assert not predictor.ready
        fresh = (MinRulePredictor if model.coupled is None else CoupledPredictor)(model)
        u, y = sequence(300)
        np.testing.assert_allclose(run(predictor, u, y), run(fresh, u, y), atol=1e-12)
