"""The neural state-space model class (rig.ident.statespace): training, Jacobians, segments,
single-step inference, model files and ``rig identify --model-class ss``."""

import zipfile

import numpy as np
import pytest
import torch
from test_ident_cli import logs  # noqa: F401  (the tiny logs fixture)
from test_observer import signals, traffic

from rig.cli import main
from rig.codec import Codec
from rig.errors import ConfigError, ModelFileError
from rig.ident import CombinedModel, load_model, save_model
from rig.ident.delays import DelayStructure, Normalisation, regressors
from rig.ident.metrics import ErrorMetrics
from rig.ident.statespace import (
    EncoderProblem,
    SimulationWindows,
    StateSpaceModel,
    init_theta,
    segment_windows,
    split,
)
from rig.ident.train import TrainConfig, train_segments
from rig.observer.offline import observe_frames


def _plant(u: np.ndarray) -> np.ndarray:
    """A second-order nonlinear system: a saturating input, a lag, a quadratic output."""
    x1 = x2 = 0.0
    y = np.zeros(len(u))
    for k in range(len(u)):
        y[k] = x2 + 0.3 * x2 * x2
        x1, x2 = 0.7 * x1 + 0.3 * np.tanh(1.5 * u[k]), 0.8 * x2 + 0.2 * x1
    return y


def _levels(rng, n: int, hold: int = 25) -> np.ndarray:
    return np.repeat(rng.uniform(-1.0, 1.0, n // hold + 1), hold)[:n]


def _small(**overrides) -> TrainConfig:
    base = dict(
        na=3,
        nb=2,
        nk=1,
        hidden=(4,),
        restarts=1,
        mode="simulation",
        model_class="ss",
        state_size=2,
        encoder_hidden=4,
        horizons=(20, 60),
        max_iter=10,
        sim_max_iter=25,
        val_fraction=0.2,
        progress=False,
    )
    base.update(overrides)
    return TrainConfig(**base)


@pytest.fixture(scope="module")
def trained():
    rng = np.random.default_rng(3)
    u = _levels(rng, 900)
    model = train_segments([(u, _plant(u))], _small())
    return model


def test_a_small_model_fits_a_nonlinear_system_on_held_out_data(trained):
    u = _levels(np.random.default_rng(11), 400)
    y = _plant(u)
    free = ErrorMetrics.of(y, trained.simulate(u, y[: trained.n0]), trained.n0)
    one = ErrorMetrics.of(y, trained.predict(u, y), trained.n0)
    assert free.fit_percent > 90.0, free
    assert one.fit_percent > 90.0, one
    assert trained.meta["model_class"] == "ss" and trained.meta["selection"] == "validation"


def _problem_data(nk=1, n_u=1, limits=None, seed=0):
    rng = np.random.default_rng(seed)
    s = DelayStructure(3, 2, nk, n_u)
    dims = (2, 3, 3)
    z = rng.normal(size=(80, n_u))
    y = np.convolve(z[:, 0], np.ones(4) / 4, "same") + 0.1 * rng.normal(size=80)
    theta = torch.as_tensor(init_theta(rng, s, dims))
    return s, dims, z, y, theta


@pytest.mark.parametrize(
    ("nk", "n_u", "limits"), [(1, 1, None), (2, 2, (-0.4, 0.5)), (1, 2, (-2.0, 0.3))]
)
def test_window_jacobian_equals_finite_differences(nk, n_u, limits):
    s, dims, z, y, theta = _problem_data(nk, n_u, limits)
    problem = SimulationWindows(z, y, s, dims, 16, limits=limits)
    enc = EncoderProblem(regressors(z, y, s), y[s.n0 :], s, dims, limits)
    for p in (problem, enc):
        r, J = p.residuals(theta)
        assert torch.equal(r, p.residuals(theta, jac=False)[0])
        eps = 1e-6
        fd = torch.stack(
            [
                (
                    p.residuals(theta + eps * e, jac=False)[0]
                    - p.residuals(theta - eps * e, False)[0]
                )
                / (2 * eps)
                for e in torch.eye(len(theta), dtype=theta.dtype)
            ],
            dim=1,
        )
        # central differences are the derivative to ~1e-9 here (no output on a clipping edge)
        assert torch.allclose(J, fd, atol=1e-6), float((J - fd).abs().max())


def test_windows_never_cross_a_segment_border():
    s, dims, z, y, theta = _problem_data()
    pairs = [(z[:40], y[:40]), (z[40:], y[40:])]
    joined = segment_windows(pairs, s, dims, 15, None)
    parts = [SimulationWindows(zz, yy, s, dims, 15) for zz, yy in pairs]
    for part, (_, yy) in zip(parts, pairs, strict=True):
        assert part.starts.min() >= s.n0 and part.starts.max() + part.horizon <= len(yy)
    r, J = joined.residuals(theta)
    expected = [p.residuals(theta) for p in parts]
    assert torch.equal(r, torch.cat([e[0] for e in expected]))
    assert torch.equal(J, torch.cat([e[1] for e in expected]))


def test_training_on_two_segments_never_joins_them():
    """A jump between two segments that a joined record would have to fit: trained apart, the
    model free-runs each segment as well as it would alone."""
    rng = np.random.default_rng(5)
    u1, u2 = _levels(rng, 500), _levels(rng, 500)
    y1, y2 = _plant(u1), _plant(u2)
    model = train_segments([(u1, y1), (u2, y2)], _small(val_fraction=0.2))
    assert model.meta["n_train"] == 1000
    for u, y in ((u1, y1), (u2, y2)):
        assert ErrorMetrics.of(y, model.simulate(u, y[: model.n0]), model.n0).fit_percent > 85


def test_predictor_equals_simulate_and_predict(trained):
    u = _levels(np.random.default_rng(2), 200)
    y = _plant(u)
    m = trained
    sim, one = m.simulate(u, y[: m.n0]), m.predict(u, y)
    # the torch window of the whole record is an independent implementation of the free run
    s = m.structure
    window = SimulationWindows(
        m.norm.u(u[:, None]), m.norm.y(y), s, (m.nx, m.enc_hidden, m.hidden), 10**6
    )
    run = m.norm.y_inverse(window.windows.run(torch.as_tensor(m.theta)).numpy()[:, 0])
    assert np.allclose(sim[m.n0 :], run, atol=1e-10)
    p = m.predictor()
    for k in range(len(u) - 1):
        p.push(u[k], y[k])
        if p.ready:
            assert p.predict_next() == pytest.approx(one[k + 1], abs=1e-12)
    p.reset()
    out = list(y[: m.n0])
    for k in range(len(u) - 1):
        p.push(u[k], out[k])
        if k + 1 >= m.n0:
            out.append(p.simulate_next())
    assert np.allclose(out, sim, atol=1e-12)


def test_a_fed_back_output_re_encodes_the_state(trained):
    """The min-rule feeds another branch's output back: the state is then the encoder's on the
    free-run delay line that holds it, as a predictor fed those outputs as measured predicts."""
    m = trained
    u = _levels(np.random.default_rng(4), 60)
    y = _plant(u)
    p, q = m.predictor(), m.predictor()
    own = None
    for k in range(40):
        if own is None:
            p.push(u[k], y[k])
            q.push(u[k], y[k])
        else:
            fed = own + 0.01  # never the model's own output
            p.push(u[k], y[k], fed)
            q.push(u[k], fed)
        if p.ready:
            own = p.simulate_next()
            assert own == pytest.approx(q.predict_next(), abs=1e-12)
    # without overrides the state recursion runs: not the encoder on the free-run line
    r = m.predictor()
    for k in range(m.n0):
        r.push(u[k], y[k])
    own = [r.simulate_next()]
    for k in range(m.n0, 30):
        r.push(u[k], y[k], own[-1])  # its own output fed back: no re-encoding
        own.append(r.simulate_next())
    sim = m.simulate(u[:31], y[: m.n0])
    assert np.allclose(own, sim[m.n0 : 31], atol=1e-12)


def test_output_limits_hold_inside_the_recurrence():
    rng = np.random.default_rng(0)
    s = DelayStructure(2, 1)
    norm = Normalisation(np.zeros(1), np.ones(1), 0.0, 1.0)
    theta = init_theta(rng, s, (2, 3, 3))
    model = StateSpaceModel.from_theta(theta, s, norm, 0.01, (2, 3, 3), (-0.05, 0.05))
    u = rng.normal(size=300) * 5
    out = model.simulate(u, np.zeros(s.n0))
    assert out[s.n0 :].min() >= -0.05 and out[s.n0 :].max() <= 0.05
    assert np.all(np.abs(model.predict(u, out)[s.n0 :]) <= 0.05)


def test_model_file_round_trip_and_bad_files(trained, tmp_path):
    path = save_model(trained, tmp_path / "ss.npz")
    back = load_model(path)
    assert isinstance(back, StateSpaceModel)
    assert np.array_equal(back.theta, trained.theta)
    assert back.meta["criterion_rmse"] == trained.meta["criterion_rmse"]
    u = _levels(np.random.default_rng(1), 100)
    y = _plant(u)
    assert np.array_equal(back.simulate(u, y), trained.simulate(u, y))
    data = path.read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelFileError) as exc:
        load_model(tmp_path / "cut.npz")
    assert "\n" not in str(exc.value) and "cut.npz" in str(exc.value)
    # an array of a shape the delays do not allow: named, one line
    with zipfile.ZipFile(path) as z:
        members = {n: z.read(n) for n in z.namelist()}
    bad = tmp_path / "bad.npz"
    with zipfile.ZipFile(bad, "w") as z:
        for name, blob in members.items():
            if name == "E.npy":
                buf = __import__("io").BytesIO()
                np.save(buf, np.zeros((trained.nx, trained.structure.d + 1)))
                blob = buf.getvalue()
            z.writestr(name, blob)
    with pytest.raises(ModelFileError) as exc:
        load_model(bad)
    assert "array E" in str(exc.value) and "\n" not in str(exc.value)


def test_weights_must_match_the_delays():
    s = DelayStructure(2, 1)
    norm = Normalisation(np.zeros(1), np.ones(1), 0.0, 1.0)
    theta = init_theta(np.random.default_rng(0), s, (2, 3, 3))
    with pytest.raises(ConfigError, match="state-space weights do not match"):
        StateSpaceModel(DelayStructure(3, 1), norm, 0.01, split(theta, s, 2, 3, 3))


def test_ss_trains_on_simulation_error_only():
    with pytest.raises(ConfigError, match="simulation error only"):
        TrainConfig(model_class="ss", mode="one_step")
    with pytest.raises(ConfigError, match="model class"):
        TrainConfig(model_class="arx")


SS_FAST = [
    "--recipe",
    "paper",
    "--model-class",
    "ss",
    "--hidden",
    "3",
    "--restarts",
    "1",
    "--no-progress",
    "--no-baselines",
    "--mpc-delays",
    "3",
    "2",
    "--apc-delays",
    "3",
    "2",
    "--keep-rejects",
    "--cutoff",
    "0",
]


def test_identify_model_class_ss_writes_models_the_observer_runs(tmp_path, logs, capsys):  # noqa: F811
    out = tmp_path / "models"
    code = main(["identify", *map(str, logs.values()), "-o", str(out), *SS_FAST])
    printed = capsys.readouterr().out
    # 1: a toy network failed an acceptance check; --keep-rejects wrote it marked rejected
    assert code in (0, 1) and "coupled (" in printed, printed
    combined = load_model(out / "combined.npz", allow_rejected=True)
    assert isinstance(combined, CombinedModel) and combined.prefilter is None
    for part in (combined.mpc, combined.apc, combined.coupled):
        assert isinstance(part, StateSpaceModel)
    assert combined.mpc.structure.na == combined.apc.structure.na == 3
    # the observer's offline path runs it through its predictor: the model's own figures
    codec = Codec()
    u, y = signals(150)
    run = observe_frames(traffic(codec, u, y), combined, codec)
    y_q = run.p_eff
    one, free = combined.predict(u, y_q), combined.simulate(u, y_q)
    n0 = combined.n0
    assert run.sim_valid[n0:].all() and not run.sim_valid[:n0].any()
    assert np.allclose(run.p_eff_sim[n0:], free[n0:], atol=1e-9)
    assert np.allclose(run.one_step_prediction()[n0:], one[n0:], atol=1e-9)


def test_identify_bad_model_class_is_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["identify", "--simulate", "-o", str(tmp_path), "--model-class", "lstm"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "invalid choice: 'lstm'" in err[-1]


def test_identify_ss_one_step_mode_is_one_line(tmp_path, logs, capsys):  # noqa: F811
    args = ["identify", *map(str, logs.values()), "-o", str(tmp_path / "m"), "--no-progress"]
    code = main([*args, "--model-class", "ss", "--mode", "one_step"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code != 0 and len(err) == 1 and "simulation error only" in err[0]
    assert not (tmp_path / "m").exists()


def test_identify_csv_model_class_ss_keeps_its_one_step_predictions(tmp_path):
    """On a table the ss model's encoder is fitted one step ahead at every sample, not only at
    the free-run windows' starts: its one-step predictions stay as good as its free run."""
    u = _levels(np.random.default_rng(8), 400, hold=10)
    y = _plant(u)
    csv = tmp_path / "t.csv"
    np.savetxt(csv, np.column_stack([u, y]), delimiter=",", header="u,y", comments="")
    out = tmp_path / "m"
    args = ["identify", "--csv", str(csv), "--u", "u", "--y", "y", "--dt", "0.01"]
    flags = ["--cutoff", "0", "--no-baselines", "--no-progress", "--restarts", "1"]
    assert main([*args, *flags, "--model-class", "ss", "-o", str(out)]) == 0
    model = load_model(out / "model.npz")
    assert isinstance(model, StateSpaceModel)
    one = ErrorMetrics.of(y, model.predict(u, y), model.n0)
    assert one.fit_percent > 95.0, one
