"""Identification engine on arrays: Jacobians, LM, NARX, baselines, metrics, filtering,
predictor."""

import json

import numpy as np
import pytest
import torch

from rig.errors import ConfigError
from rig.ident import (
    DelayStructure,
    TrainConfig,
    error_metrics,
    fit_arx,
    fit_hammerstein,
    lm,
    lowpass,
    rms_reduction,
    train_narx,
)
from rig.ident.delays import regressors
from rig.ident.lm import OneStepProblem, Regularised, SimulationProblem, levenberg_marquardt
from rig.ident.narx import split_theta
from rig.ident.train import settles_at_held_inputs
from rig.vocab import STEP_S


def _nonlinear_system(u: np.ndarray) -> np.ndarray:
    y = np.zeros(len(u))
    for k in range(2, len(u)):
        y[k] = 0.6 * y[k - 1] - 0.1 * y[k - 2] + np.tanh(2.0 * u[k - 1]) + 0.3 * u[k - 2] ** 2
    return y


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(1)
    u, uv = rng.uniform(-1, 1, 1500), rng.uniform(-1, 1, 600)
    y = _nonlinear_system(u) + 0.01 * rng.normal(size=len(u))
    return u, y, uv, _nonlinear_system(uv)


def _reference_rollout(problem: SimulationProblem, theta: torch.Tensor, limits):
    """Plain autograd-friendly free run, to check the analytic sensitivities against."""
    s = problem.structure
    W1, b1, w2, b2 = split_theta(theta, problem.hidden, s.d)
    xu, target = torch.as_tensor(problem.xu), torch.as_tensor(problem.t)
    yh, outs = torch.as_tensor(problem.y0), []
    for k in range(target.shape[0]):
        yk = torch.sigmoid(torch.cat([yh, xu[k]], 1) @ W1.T + b1) @ w2 + b2
        if limits is not None:
            yk = yk.clamp(*limits)
        outs.append(yk)
        yh = torch.cat([yk[:, None], yh[:, :-1]], 1)
    return (torch.stack(outs) - target).reshape(-1)


@pytest.mark.parametrize("limits", [None, (-0.3, 0.4)])
def test_simulation_jacobian_matches_autograd(limits):
    rng = np.random.default_rng(0)
    s = DelayStructure(3, 2, 1, 2)
    z, y = rng.normal(size=(120, 2)), rng.normal(size=120)
    problem = SimulationProblem(z, y, s, hidden=4, horizon=30, limits=limits)
    theta = torch.tensor(rng.normal(size=problem.n_params) * 0.7)
    r, J = problem.residuals(theta)
    reference = _reference_rollout(problem, theta, limits)
    J_ref = torch.func.jacrev(lambda t: _reference_rollout(problem, t, limits))(theta)
    assert problem.n_windows > 1
    assert torch.allclose(r, reference, atol=1e-12)
    assert torch.allclose(J, J_ref, atol=1e-10)


def test_one_step_jacobian_matches_autograd():
    rng = np.random.default_rng(2)
    s = DelayStructure(2, 3, 1, 1)
    z, y = rng.normal(size=(80, 1)), rng.normal(size=80)
    problem = Regularised(OneStepProblem(regressors(z, y, s), y[s.n0 :], hidden=3), l2=1e-3)
    theta = torch.tensor(rng.normal(size=problem.n_params))
    _, J = problem.residuals(theta)
    J_ref = torch.func.jacrev(lambda t: problem.residuals(t, jac=False)[0])(theta)
    assert torch.allclose(J, J_ref, atol=1e-12)


def test_lm_recovers_a_teacher_network():
    rng = np.random.default_rng(3)
    s = DelayStructure(2, 1, 1, 1)
    z, y = rng.normal(size=(400, 1)), rng.normal(size=400)
    x = regressors(z, y, s)
    teacher = torch.tensor(rng.normal(size=3 * s.d + 2 * 3 + 1))
    target = OneStepProblem(x, np.zeros(len(x)), 3).residuals(teacher, jac=False)[0].numpy()
    problem = OneStepProblem(x, target, 3)
    best = min(
        (
            levenberg_marquardt(
                problem, torch.tensor(rng.normal(size=problem.n_params) * 0.5), max_iter=300
            )
            for _ in range(3)
        ),
        key=lambda res: res.cost,
    )
    assert best.cost < 1e-12
    assert best.reason in ("gradient", "step", "cost")


def test_narx_beats_baselines_and_simulation_training_helps(data):
    u, y, uv, yv = data
    cfg = dict(na=2, nb=1, hidden=(4,), restarts=2, progress=False, seed=0)
    one = train_narx(u, y, TrainConfig(mode="one_step", **cfg))
    sim = train_narx(u, y, TrainConfig(mode="simulation", horizons=(40,), sim_max_iter=30, **cfg))
    arx, ham = fit_arx(u, y, 2, 1), fit_hammerstein(u, y, 2, 1)
    e = {
        name: error_metrics(yv, m.simulate(uv, yv), m.n0)["rmse"]
        for name, m in (("one", one), ("sim", sim), ("arx", arx), ("ham", ham))
    }
    assert e["one"] < 0.5 * e["ham"] < 0.5 * e["arx"]
    # Simulation training starts from the one-step solutions and keeps the best free run on
    # the held-out tail, so it can only improve on the one-step model there.
    held_out = slice(int(0.8 * len(y)), None)
    one_free_run = error_metrics(y[held_out], one.simulate(u[held_out], y[held_out]), one.n0)[
        "rmse"
    ]
    assert sim.meta["criterion_rmse"] <= one_free_run + 1e-9
    assert e["sim"] < 1.5 * e["one"]
    assert sim.meta["mode"] == "simulation" and len(sim.meta["train_sha256"]) == 64
    assert one.predict(uv, yv)[: one.n0].tolist() == yv[: one.n0].tolist()


def test_arx_recovers_a_linear_system():
    rng = np.random.default_rng(4)
    u = rng.normal(size=(500, 2))
    y = np.zeros(500)
    for k in range(2, 500):
        y[k] = 1.2 * y[k - 1] - 0.5 * y[k - 2] + 0.7 * u[k - 1, 0] - 0.2 * u[k - 2, 1] + 0.3
    m = fit_arx(u, y, na=2, nb=1)
    assert error_metrics(y, m.simulate(u, y), m.n0)["rmse"] < 1e-9
    h = fit_hammerstein(u, y, na=2, nb=1)
    assert error_metrics(y, h.simulate(u, y), h.n0)["rmse"] < 1e-6


def test_output_error_refit_simulates_where_least_squares_arx_diverges():
    """A slow, smooth system sampled fast: least-squares ARX extrapolates well one step
    ahead and is unstable in simulation; the output-error refit simulates it."""
    from scipy import signal as sps

    from rig.ident.baselines import refit_output_error

    rng = np.random.default_rng(7)
    u = sps.lfilter(*sps.butter(2, 0.05), rng.uniform(-1, 1, 3000))
    y = sps.lfilter([0.0, 0.02, 0.01], [1.0, -1.8, 0.83], u) + 0.002 * rng.normal(size=3000)
    arx = fit_arx(u, y, 4, 3)
    oe = refit_output_error(arx, u, y)
    assert isinstance(oe, type(arx)) and oe.meta["fit"] == "output error"
    e = {
        name: error_metrics(y, m.simulate(u, y), m.n0)["fit_percent"]
        for name, m in (("arx", arx), ("oe", oe))
    }
    assert e["oe"] > 95 and e["oe"] > e["arx"]
    ham = refit_output_error(fit_hammerstein(u, y, 4, 3), u, y)
    np.testing.assert_array_equal(ham.knots, fit_hammerstein(u, y, 4, 3).knots)


def test_hammerstein_captures_a_static_nonlinearity():
    rng = np.random.default_rng(5)
    u = rng.uniform(-2, 2, 2000)
    g = np.clip(u, -0.5, 1.0)  # a saturating actuator ahead of linear dynamics
    y = np.zeros(len(u))
    for k in range(2, len(u)):
        y[k] = 1.1 * y[k - 1] - 0.3 * y[k - 2] + g[k - 1] + 0.5 * g[k - 2]
    arx, ham = fit_arx(u, y, 2, 1), fit_hammerstein(u, y, 2, 1, n_knots=8)
    e_arx = error_metrics(y, arx.simulate(u, y), 2)["rmse"]
    e_ham = error_metrics(y, ham.simulate(u, y), 2)["rmse"]
    assert e_ham < 0.1 * e_arx


def test_predictor_matches_batch_paths(data):
    u, y, uv, yv = data
    m = train_narx(
        u, y, TrainConfig(na=3, nb=2, hidden=(3,), restarts=1, max_iter=20, progress=False)
    )
    one, sim = m.predict(uv, yv), m.simulate(uv, yv)
    p = m.predictor()
    got_one, got_sim = [], []
    for k in range(len(uv) - 1):
        p.push(uv[k], yv[k])
        if p.ready:
            got_one.append(p.predict_next())
            got_sim.append(p.simulate_next())
    assert np.allclose(got_one, one[m.n0 :], atol=1e-12)
    assert np.allclose(got_sim, sim[m.n0 :], atol=1e-12)
    p.reset()
    assert not p.ready


def test_output_limits_clip_simulation(data):
    u, y, uv, yv = data
    m = fit_arx(u, y, 2, 1, output_limits=(-0.5, 0.8))
    sim = m.simulate(uv, yv)
    assert sim[m.n0 :].max() <= 0.8 and sim[m.n0 :].min() >= -0.5


def test_metrics_by_hand():
    y = np.array([0.0, 1.0, 2.0, 3.0])
    yhat = np.array([0.0, 1.0, 2.0, 5.0])
    m = error_metrics(y, yhat)
    assert m["rmse"] == pytest.approx(1.0)
    assert m["max_abs"] == pytest.approx(2.0)
    assert m["fit_percent"] == pytest.approx(100 * (1 - 2 / np.sqrt(5)))
    assert error_metrics(y, y)["fit_percent"] == 100.0
    assert error_metrics(y, yhat, start=1)["rmse"] == pytest.approx(np.sqrt(4 / 3))
    assert rms_reduction(0.36, 1.0) == pytest.approx(64.0)
    with pytest.raises(ConfigError):
        error_metrics(y, yhat[:3])


def test_evaluations_are_typed_and_keep_the_metrics_json_layout(tmp_path):
    """``metrics.json`` is written from dataclasses, byte for byte in the layout readers know."""
    from rig.ident.metrics import ErrorMetrics, Evaluation
    from rig.ident.report import write_metrics

    y = np.array([0.0, 1.0, 2.0, 3.0])
    one = ErrorMetrics.of(y, np.array([0.0, 1.0, 2.0, 3.5]))
    free = ErrorMetrics.of(y, y)
    assert one.as_dict() == error_metrics(y, np.array([0.0, 1.0, 2.0, 3.5]))
    ev = Evaluation(one_step=one, free_run=free)
    assert ev["free_run"]["fit_percent"] == ev.free_run.fit_percent == 100.0  # dict-style reads
    assert dict(ev.items()) == {"one_step": one, "free_run": free}
    with pytest.raises(KeyError):
        ev["simulation"]
    path = write_metrics({"val": {"rnn": ev}}, tmp_path / "metrics.json")
    expected = {
        "val": {
            "rnn": {
                "free_run": {"fit_percent": 100.0, "max_abs": 0.0, "p99_abs": 0.0, "rmse": 0.0},
                "one_step": {
                    "fit_percent": one.fit_percent,
                    "max_abs": 0.5,
                    "p99_abs": one.p99_abs,
                    "rmse": 0.25,
                },
            }
        }
    }
    assert path.read_text() == json.dumps(expected, indent=2, sort_keys=True) + "\n"
    assert path.read_text().startswith('{\n  "val": {\n    "rnn": {\n      "free_run": {\n')


def test_weight_decay_is_relative_to_the_mean_square_also_on_stacked_problems():
    rng = np.random.default_rng(5)
    s = DelayStructure(2, 1, 1, 1)
    z, y = rng.normal(size=(300, 1)), rng.normal(size=300)
    problem = OneStepProblem(regressors(z, y, s), y[s.n0 :], 3)
    theta = torch.tensor(rng.normal(size=problem.n_params))
    n = problem.residuals(theta, jac=False)[0].numel()
    plain = Regularised(problem, 1e-2).residuals(theta, jac=False)[0].square().sum() / n
    stacked = (
        Regularised(lm.Stacked([(problem, 1.0)]), 1e-2)
        .residuals(theta, jac=False)[0]
        .square()
        .sum()
    )
    assert float(stacked) == pytest.approx(float(plain), rel=1e-12)


def test_composite_problems_give_the_normal_equations_of_their_stacked_jacobian():
    rng = np.random.default_rng(6)
    s = DelayStructure(2, 2, 1, 1)
    parts = []
    for n in (150, 90):
        z, y = rng.normal(size=(n, 1)), rng.normal(size=n)
        parts.append((z, y))
    sims = lm.Segments([SimulationProblem(z, y, s, 3, 25, limits=(-1.0, 1.2)) for z, y in parts])
    one = OneStepProblem(regressors(*parts[0], s), parts[0][1][s.n0 :], 3)
    problem = Regularised(lm.Stacked([(sims, 1.0), (one, 0.3)]), 1e-3)
    theta = torch.tensor(rng.normal(size=problem.n_params) * 0.5)
    r_ref, J = problem.residuals(theta)
    r, A, g = lm.normal_equations(problem, theta)
    assert torch.equal(r, r_ref)
    assert torch.allclose(A, J.T @ J, rtol=1e-12, atol=1e-12)
    assert torch.allclose(g, J.T @ r_ref, rtol=1e-12, atol=1e-12)


def test_the_gram_matrix_is_symmetric_and_equals_the_full_product():
    rng = np.random.default_rng(7)
    J = torch.tensor(rng.normal(size=(400, 23)))
    for jacobian in (J, J[::2], J[:, 3:]):  # row-major, strided rows, a column slice
        A = lm.gram_matrix(jacobian)
        assert torch.equal(A, A.T)
        assert torch.allclose(A, jacobian.T @ jacobian, rtol=1e-12, atol=1e-10)


def test_settling_check_rejects_a_network_that_oscillates_at_held_inputs():
    from rig.ident.delays import Normalisation
    from rig.ident.train import _settles

    s = DelayStructure(1, 0, 1, 1)
    norm = Normalisation(np.array([0.0]), np.array([1.0]), 0.0, 1.0)
    u, y = np.linspace(-1, 1, 200)[:, None], np.linspace(-1, 1, 200)
    # y[k+1] = 4 sigmoid(g y[k] + u[k]) - 2: slope g at the fixed point; g < -1 oscillates.
    oscillating = np.array([-20.0, 0.5, 0.0, 4.0, -2.0])
    settling = np.array([0.1, 0.5, 0.0, 4.0, -2.0])
    assert not _settles(oscillating, 1, s, norm, u, y, STEP_S, None)
    assert _settles(settling, 1, s, norm, u, y, STEP_S, None)


class _PairStub:
    """A two-input model that settles everywhere but at high PCSV with low SOL duty."""

    structure = DelayStructure(1, 1, 1, 2)
    output_limits = None

    def __init__(self, bad: bool) -> None:
        self.bad = bad

    def simulate(self, u, y0):
        pcsv, sol = u[0]
        if self.bad and pcsv > 25.0 and sol < 30.0:
            return 5.0 + 0.5 * (-1.0) ** np.arange(len(u))  # a limit cycle
        return np.full(len(u), 5.0)


def test_the_settling_check_of_two_inputs_holds_every_pair_of_their_dwelled_levels():
    """The duties rise together but for one dwell at (30 %, 20 %): off the diagonal of
    equal quantiles, where a network can oscillate while it settles along the diagonal."""
    pairs = [(10.0, 20.0, 300), (20.0, 60.0, 300), (30.0, 100.0, 300), (30.0, 20.0, 60)]
    u = np.vstack([np.tile([p, s], (n, 1)) for p, s, n in pairs])
    y = np.linspace(4.0, 6.0, len(u))
    assert settles_at_held_inputs(_PairStub(bad=False), u, y)
    assert not settles_at_held_inputs(_PairStub(bad=True), u, y)


def test_dwelled_levels_leave_out_where_a_low_passed_step_rings():
    from scipy.signal import butter, filtfilt

    from rig.ident.train import STEADY_MIN_SAMPLES, steady_inputs

    levels = np.repeat([10.0, 30.0, 10.0, 20.0, 30.0, 10.0], 200)
    b, a = butter(2, 0.2)
    filtered = filtfilt(b, a, levels)
    assert filtered.min() < 9.9 and filtered.max() > 30.1  # the filter rings
    sol = filtfilt(b, a, np.full(len(levels), 100.0))  # 100 % +- 1e-14
    held = steady_inputs(np.column_stack([filtered, sol]))
    assert STEADY_MIN_SAMPLES <= len(held) < len(levels)
    assert held[:, 0].min() == pytest.approx(10.0, abs=0.05)
    assert held[:, 0].max() == pytest.approx(30.0, abs=0.05)
    sweep = np.linspace(10.0, 30.0, 1200)[:, None]
    assert len(steady_inputs(sweep)) == len(sweep)  # never dwells: every sample


def test_init_replaces_the_random_start(data):
    u, y, uv, yv = data
    base = dict(na=2, nb=2, nk=1, hidden=(4,), restarts=1, progress=False, val_fraction=0.0)
    teacher = train_narx(u, y, TrainConfig(mode="one_step", max_iter=30, **base))
    calls = []

    def init(norm, structure, hidden, rng):
        calls.append((structure.d, hidden))
        return teacher.theta

    copy = train_narx(u, y, TrainConfig(mode="one_step", max_iter=0, **base), init=init)
    assert calls == [(teacher.structure.d, 4)]
    np.testing.assert_allclose(copy.simulate(uv, yv), teacher.simulate(uv, yv), atol=1e-9)
    with pytest.raises(ConfigError, match="init gave"):
        train_narx(
            u, y, TrainConfig(mode="one_step", max_iter=0, **base), init=lambda *a: np.zeros(3)
        )


def test_lowpass_is_zero_phase():
    dt = STEP_S
    t = np.arange(0, 20, dt)
    slow, fast = np.sin(2 * np.pi * 1.0 * t), np.sin(2 * np.pi * 30.0 * t)
    out = lowpass(slow + fast, dt)
    inner = slice(200, -200)
    assert np.max(np.abs(out[inner] - slow[inner])) < 0.02  # no lag, fast part gone
    with pytest.raises(ConfigError, match="cut-off"):
        lowpass(slow, dt=0.1)


@pytest.mark.parametrize(
    "kwargs, match",
    [(dict(na=0, nb=1), "na"), (dict(na=2, nb=-1), "nb"), (dict(na=2, nb=1, nk=0), "nk")],
)
def test_bad_structure_is_a_clear_error(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        DelayStructure(**kwargs)


def test_bad_training_input_is_a_clear_error():
    with pytest.raises(ConfigError, match="mode"):
        TrainConfig(mode="adam")
    with pytest.raises(ConfigError, match="too few"):
        train_narx(np.zeros(5), np.zeros(5), TrainConfig(na=3, nb=3, progress=False))
    with pytest.raises(ConfigError, match="NaN"):
        train_narx(np.full(100, np.nan), np.zeros(100), TrainConfig(na=2, nb=1, progress=False))


def test_diverging_free_run_stays_finite_without_warnings():
    """An unstable model without output limits: the free run is held at the divergence
    bound, so there is no overflow warning and the metrics are finite and show the failure."""
    import warnings

    from rig.ident import ArxModel, Normalisation
    from rig.ident.delays import DIVERGENCE_BOUND

    norm = Normalisation(np.zeros(1), np.ones(1), 0.0, 1.0)
    unstable = ArxModel(DelayStructure(1, 0, 1, 1), norm, STEP_S, np.array([1.5, 0.1]), 0.0)
    u, y = np.ones(5000), np.sin(np.arange(5000) * 0.01)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sim = unstable.simulate(u, y)
        m = error_metrics(y, sim, unstable.n0)
    assert np.all(np.isfinite(sim)) and np.abs(sim).max() == pytest.approx(DIVERGENCE_BOUND)
    assert all(np.isfinite(v) for v in m.values())
    assert m["max_abs"] > 0.99 * DIVERGENCE_BOUND and m["fit_percent"] < -1e3
