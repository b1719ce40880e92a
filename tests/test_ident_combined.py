"""The combined model: the paper's min-rule (one-step uses the measured pressure while the MPC
level limits) and the coupled part on both duties that is the combined prediction when present."""

from __future__ import annotations

import numpy as np
import pytest

from rig.errors import ConfigError
from rig.ident import (
    CombinedModel,
    DelayStructure,
    NarxModel,
    Normalisation,
    load_model,
    save_model,
)
from rig.ident.combined import CoupledPredictor, MinRulePredictor
from rig.ident.dataset import record_from_arrays
from rig.ident.pipeline import (
    apc_warm_start,
    default_config,
    identify,
    save,
    training_records,
)
from rig.ident.report import write_report
from rig.profiles import PRESETS
from rig.vocab import ModelKind, PresetName, RecordKind


def _level(level: float) -> NarxModel:
    """An APC part whose output is ``level`` whatever the input (zero hidden weights)."""
    s = DelayStructure(2, 1, 1, 1)
    norm = Normalisation(np.array([50.0]), np.array([20.0]), 0.0, 1.0)
    return NarxModel(s, norm, 0.01, np.zeros((1, s.d)), np.zeros(1), np.zeros(1), level)


def _saturated(coupled: bool) -> CombinedModel:
    """An MPC part below an APC part that never limits: the clutch always at the supply level."""
    return CombinedModel(
        _narx(1, 4, 3, 1, 7.0),
        _level(20.0),
        coupled=_narx(3, 3, 2, 2, 3.0) if coupled else None,
    )


@pytest.mark.parametrize("coupled", [False, True])
def test_one_step_at_saturation_follows_the_measurement(coupled):
    """While the MPC level limits (SOL at 100 %), the combined one-step prediction is the MPC
    part's one-step prediction from the measured pressure, not its free run."""
    model = _saturated(coupled)
    rng = np.random.default_rng(5)
    n = 400
    u = np.column_stack([20 + 8 * np.sin(np.arange(n) / 31), np.full(n, 100.0)])
    y = 6.5 + np.sin(np.arange(n) / 17) + rng.normal(0, 0.05, n)
    one = model.predict(u, y)
    mpc_alone = model.mpc.predict(u[:, :1], y)
    start = model.n0 if not coupled else max(model.n0, CoupledPredictor(model).hold_steps)
    np.testing.assert_allclose(one[start:], mpc_alone[start:], rtol=0, atol=1e-12)
    assert not np.allclose(one[start:], model.mpc.simulate(u[:, :1], y)[start:], atol=1e-3)


@pytest.mark.parametrize("rule", [False, True])
def test_predictor_starts_at_the_measured_level(rule):
    """At the corner PCSV 10 % / SOL 100 % with the clutch at the MPC part's steady level, the
    first prediction after the delay lines fill is that level."""
    model = _saturated(coupled=True)
    model = model.min_rule if rule else model
    steady = model.mpc.simulate(np.full(3000, 10.0), np.full(3000, 9.0))[-1]
    p = model.predictor()
    for _ in range(model.n0 + 1):
        p.push((10.0, 100.0), steady)
    assert p.predict_next() == pytest.approx(steady, abs=1e-6)


def _narx(seed: int, na: int, nb: int, n_u: int, y_mean: float) -> NarxModel:
    rng = np.random.default_rng(seed)
    structure = DelayStructure(na, nb, 1, n_u)
    norm = Normalisation(np.full(n_u, 40.0), np.full(n_u, 20.0), y_mean, 2.0)
    return NarxModel(
        structure,
        norm,
        0.01,
        rng.normal(0, 0.3, (3, structure.d)),
        rng.normal(0, 0.1, 3),
        rng.normal(0, 0.5, 3),
        0.0,
        output_limits=(-2.0, 9.0),
        meta={"prefilter": {"sos": [[1, 0, 0, 1, 0, 0]]}},
    )


@pytest.fixture(scope="module")
def coupled_model():
    return CombinedModel(
        _narx(1, 4, 3, 1, 7.0), _narx(2, 3, 2, 1, 3.0), coupled=_narx(3, 3, 2, 2, 3.0)
    )


def _duties(n=300, seed=0):
    rng = np.random.default_rng(seed)
    smooth = lambda lo, hi: np.convolve(rng.uniform(lo, hi, n + 9), np.ones(10) / 10, mode="valid")  # noqa: E731
    return np.column_stack([smooth(10, 30), smooth(20, 100)])


def _coupled_alone(model, u, y, free_run):
    """The coupled part's own run from the combined model's first ``n0`` outputs."""
    p, out = model.coupled.predictor(), np.array(y, dtype=float)
    for k in range(len(u) - 1):
        p.push(u[k], out[k] if free_run else y[k])
        if k + 1 >= model.n0:
            out[k + 1] = p.simulate_next() if free_run else p.predict_next()
    return out


def test_coupled_part_is_the_combined_prediction_while_both_duties_move(coupled_model):
    u = _duties()
    y = np.sin(np.arange(len(u)) / 20.0) * 3.0 + 2.0
    assert coupled_model.n0 == max(
        coupled_model.mpc.n0, coupled_model.apc.n0, coupled_model.coupled.n0
    )
    np.testing.assert_allclose(
        coupled_model.predict(u, y), _coupled_alone(coupled_model, u, y, False), atol=1e-12
    )
    np.testing.assert_allclose(
        coupled_model.simulate(u, y), _coupled_alone(coupled_model, u, y, True), atol=1e-12
    )
    assert coupled_model.prefilter == coupled_model.coupled.meta["prefilter"]
    assert coupled_model.structure_name == "coupled"


@pytest.mark.parametrize("column, hold", [(1, 100.0), (0, 10.0)])  # an MPC set, an APC set
def test_min_rule_predicts_while_a_duty_is_held(coupled_model, column, hold):
    """Where the MPC and APC parts were identified (SOL 100 % or PCSV 10 %), the min-rule
    predicts."""
    u = _duties(seed=4)
    u[:, column] = hold
    y = np.linspace(-1.0, 7.0, len(u))
    paper = coupled_model.min_rule
    np.testing.assert_array_equal(coupled_model.predict(u, y), paper.predict(u, y))
    np.testing.assert_array_equal(coupled_model.simulate(u, y), paper.simulate(u, y))


def test_the_coupled_part_takes_over_when_the_held_duty_moves(coupled_model):
    u = _duties(seed=5)
    u[:150, 1] = 100.0  # SOL held up to step 149, then moving
    y = np.linspace(-1.0, 7.0, len(u))
    one = coupled_model.predict(u, y)
    paper, alone = coupled_model.min_rule.predict(u, y), _coupled_alone(coupled_model, u, y, False)
    np.testing.assert_array_equal(one[:151], paper[:151])
    np.testing.assert_allclose(one[151:], alone[151:], atol=1e-12)
    assert not np.allclose(one[151:], paper[151:])


def test_predictor_steps_match_the_batch_runs(coupled_model):
    """The observer's per-step path (push, predict_next, simulate_next) gives the batch results."""
    u = _duties(seed=1)
    y = np.cos(np.arange(len(u)) / 15.0) * 2.0 + 3.0
    one, free = coupled_model.predict(u, y), coupled_model.simulate(u, y)
    p_one, p_free = coupled_model.predictor(), coupled_model.predictor()
    n0 = coupled_model.n0
    sim = y[:n0].tolist()
    for k in range(len(u) - 1):
        p_one.push(u[k], y[k])
        p_free.push(u[k], sim[k])
        if k + 1 >= n0:
            assert p_one.ready
            assert p_one.predict_next() == pytest.approx(one[k + 1], abs=1e-9)
            sim.append(p_free.simulate_next())
    np.testing.assert_allclose(sim, free, atol=1e-9)


def test_min_rule_is_the_papers_combination(coupled_model):
    paper = coupled_model.min_rule
    assert (
        paper.coupled is None and paper.mpc is coupled_model.mpc and paper.apc is coupled_model.apc
    )
    assert paper.min_rule is paper and paper.structure_name == "min-rule"
    assert isinstance(paper.predictor(), MinRulePredictor)
    u = _duties(seed=2)
    y = np.linspace(-1.0, 7.0, len(u))
    direct = CombinedModel(coupled_model.mpc, coupled_model.apc)
    np.testing.assert_array_equal(paper.simulate(u, y), direct.simulate(u, y))
    np.testing.assert_array_equal(paper.predict(u, y), direct.predict(u, y))
    assert not np.allclose(paper.simulate(u, y), coupled_model.simulate(u, y))


def test_coupled_model_file_round_trip(tmp_path, coupled_model):
    path = save_model(coupled_model, tmp_path / "combined.npz")
    loaded = load_model(path)
    assert isinstance(loaded, CombinedModel) and loaded.coupled is not None
    u = _duties(seed=3)
    y = np.linspace(-1.0, 6.0, len(u))
    np.testing.assert_array_equal(loaded.simulate(u, y), coupled_model.simulate(u, y))
    np.testing.assert_array_equal(
        loaded.min_rule.predict(u, y), coupled_model.min_rule.predict(u, y)
    )
    paper = load_model(save_model(coupled_model.min_rule, tmp_path / "paper.npz"))
    assert paper.coupled is None


def test_apc_warm_start_is_the_apc_network_at_any_pcsv_duty(coupled_model):
    apc = coupled_model.apc
    structure = DelayStructure(apc.structure.na, apc.structure.nb, 1, 2)
    norm = Normalisation(np.array([20.0, 55.0]), np.array([6.0, 25.0]), 4.0, 3.0)
    theta = apc_warm_start(apc)(norm, structure, apc.hidden + 2, np.random.default_rng(0))
    start = NarxModel.from_theta(theta, apc.hidden + 2, structure, norm, apc.dt)
    u = _duties(seed=6)
    y = np.sin(np.arange(len(u)) / 10.0) * 3.0 + 2.0
    np.testing.assert_allclose(start.predict(u, y), apc.predict(u[:, 1:], y), atol=1e-9)
    with pytest.raises(ConfigError, match="cannot start from"):
        apc_warm_start(apc)(norm, structure, apc.hidden - 1, np.random.default_rng(0))


def test_coupled_part_needs_both_duties():
    with pytest.raises(ConfigError, match="coupled part must have 2 inputs"):
        CombinedModel(
            _narx(1, 4, 3, 1, 7.0), _narx(2, 3, 2, 1, 3.0), coupled=_narx(3, 3, 2, 1, 3.0)
        )


def test_coupled_training_record_is_never_a_validation():
    n = 300
    u = _duties(n)
    y = np.linspace(0.0, 5.0, n)
    rec = lambda name, kind, p, s: record_from_arrays(name, p, s, y, kind=kind, cutoff_hz=None)  # noqa: E731
    mpc = rec(PresetName.MPC_ID, RecordKind.MPC, u[:, 0], np.full(n, 100.0))
    apc = rec(PresetName.APC_ID, RecordKind.APC, np.full(n, 10.0), u[:, 1])
    validation = rec(PresetName.COMBINED, RecordKind.COMBINED, u[:, 0], u[:, 1])
    assert set(training_records([mpc, apc, validation])) == {RecordKind.MPC, RecordKind.APC}
    chosen = training_records(
        [mpc, apc, validation, rec(PresetName.COMBINED_ID, RecordKind.COMBINED, u[:, 0], u[:, 1])]
    )
    assert [r.name for r in chosen[RecordKind.COMBINED]] == [PresetName.COMBINED_ID]
    assert PRESETS[PresetName.COMBINED_ID].seed != PRESETS[PresetName.COMBINED].seed


def test_identify_trains_the_coupled_part_and_reports_the_min_rule(tmp_path):
    n = 500
    rng = np.random.default_rng(4)
    smooth = lambda lo, hi: np.convolve(rng.uniform(lo, hi, n + 19), np.ones(20) / 20, mode="valid")  # noqa: E731
    toy = lambda p, s: np.minimum(np.clip((s - 50.0) * 0.2, -1.5, None), 8.0 - 0.12 * (p - 10.0))  # noqa: E731
    sets = {
        PresetName.MPC_ID: (smooth(10, 30), np.full(n, 100.0), RecordKind.MPC),
        PresetName.APC_ID: (np.full(n, 10.0), smooth(20, 100), RecordKind.APC),
        PresetName.COMBINED_ID: (smooth(10, 30), smooth(20, 100), RecordKind.COMBINED),
        PresetName.COMBINED: (smooth(10, 30), smooth(20, 100), RecordKind.COMBINED),
    }
    records = [
        record_from_arrays(name, p, s, toy(p, s), kind=kind, cutoff_hz=None)
        for name, (p, s, kind) in sets.items()
    ]
    fast = {"na": 2, "nb": 1, "hidden": (2,), "mode": "one_step", "max_iter": 5, "progress": False}
    configs = {kind: default_config(kind, recipe="paper", **fast) for kind in ModelKind}
    result = identify(records, configs, baselines=False)
    rnn = result.combined["rnn"]
    assert rnn.coupled is not None and rnn.coupled.meta["trained_on"] == PresetName.COMBINED_ID
    assert set(result.min_rule_metrics) == set(result.combined_metrics) == set(sets)
    validation = PresetName.COMBINED
    assert result.combined_metrics[validation] == result.metrics[validation]["rnn"]
    assert set(result.min_rule_predictions) == {PresetName.COMBINED_ID, PresetName.COMBINED}
    assert ModelKind.COMBINED in result.seconds
    # a toy recipe may fail the quality gate; this test is about the coupled part's wiring
    save(result, tmp_path / "models", keep_rejects=bool(result.rejected))
    combined = load_model(tmp_path / "models" / "combined.npz", allow_rejected=True)
    assert combined.coupled is not None
    text = write_report(result, tmp_path / "report").read_text()
    assert "Fig. 6 min-rule" in text and "coupled RNN" in text
