"""The quality gate: a network that fails an acceptance check is never saved unless asked."""

import json

import numpy as np
import pytest
from test_ident_cli import FAST, _toy
from test_ident_dataset import write_log

import rig.ident.persistence as persistence
from rig.cli import main
from rig.errors import ModelFileError
from rig.ident import load_model
from rig.ident.acceptance import check_network, held_out_segment
from rig.ident.delays import DelayStructure, Normalisation
from rig.ident.narx import NarxModel
from rig.profiles.presets import PCSV_HOLD, SOL_HOLD
from rig.vocab import STEP_S, PresetName, RecordKind

N = 600


def _levels(rng, lo, hi):
    levels = np.repeat(rng.uniform(lo, hi, N // 30 + 1), 30)[: N + 4]
    return np.round(np.convolve(levels, np.ones(5) / 5, mode="valid")[:N], 2)


def _logs(d, noise: bool):
    """MPC and APC training logs: the toy cascade, or (``noise``) pressures that are pure noise."""
    rng = np.random.default_rng(7)
    sets = {
        PresetName.MPC_ID: (_levels(rng, 10, 30), np.full(N, SOL_HOLD), RecordKind.MPC),
        PresetName.APC_ID: (np.full(N, PCSV_HOLD), _levels(rng, 20, 100), RecordKind.APC),
    }
    paths = []
    for name, (pcsv, sol, kind) in sets.items():
        p = np.round(rng.uniform(0.5, 6.0, N), 3) if noise else _toy(pcsv, sol)
        meta = {"experiment": {"preset": name.value, "profile": {"kind": kind.value}}}
        paths.append(str(write_log(d / f"{name}.log", pcsv, sol, p, meta=meta)))
    return paths


@pytest.fixture(scope="module")
def noise_logs(tmp_path_factory):
    return _logs(tmp_path_factory.mktemp("noise"), noise=True)


def test_nothing_acceptable_exits_non_zero_and_writes_no_model(tmp_path, noise_logs, capsys):
    out = tmp_path / "models"
    code = main(["identify", *noise_logs, "-o", str(out), "--no-baselines", *FAST])
    err = capsys.readouterr().err.strip()
    assert code == 1 and len(err.splitlines()) == 1
    assert "the MPC RNN (mpc.npz) failed the 'held_out_fit' check" in err
    assert "below the 50 % floor" in err and "no model written" in err
    assert not out.exists()
    assert not list(tmp_path.iterdir())  # no staging directory left behind either


def test_a_rejected_run_leaves_existing_models_as_they_were(tmp_path, noise_logs, capsys):
    out = tmp_path / "models"
    out.mkdir()
    (out / "mpc.npz").write_bytes(b"the models of an earlier run")
    assert main(["identify", *noise_logs, "-o", str(out), "--no-baselines", *FAST]) == 1
    assert [p.name for p in out.iterdir()] == ["mpc.npz"]
    assert (out / "mpc.npz").read_bytes() == b"the models of an earlier run"


def test_keep_rejects_writes_them_marked_rejected(tmp_path, noise_logs, capsys):
    out, report = tmp_path / "models", tmp_path / "report"
    args = ["-o", str(out), "--report", str(report), "--no-baselines", "--keep-rejects", *FAST]
    code = main(["identify", *noise_logs, *args])
    err = capsys.readouterr().err.strip()
    assert code == 1 and len(err.splitlines()) == 1 and "marked rejected" in err
    header = json.loads(bytes(np.load(out / "mpc.npz")["header"]))
    assert header["rejected"]["check"] == "held_out_fit"
    assert "below the 50 % floor" in header["rejected"]["reason"]
    combined = json.loads(bytes(np.load(out / "combined.npz")["header"]))
    assert set(combined["rejected"]) == {"check", "reason"}
    with pytest.raises(ModelFileError, match="rejected"):
        load_model(out / "mpc.npz")  # the observer's loader refuses it
    assert load_model(out / "mpc.npz", allow_rejected=True).structure.na == 3
    assert "Rejected by the acceptance checks" in (report / "report.md").read_text()


def test_a_failure_while_saving_leaves_the_models_directory_untouched(tmp_path, monkeypatch):
    out = tmp_path / "models"
    out.mkdir()
    (out / "apc.npz").write_bytes(b"earlier")
    calls = []

    def failing(model, path):
        calls.append(path)
        if len(calls) == 2:
            raise OSError("disk full")
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"new")
        return path

    monkeypatch.setattr(persistence, "save_model", failing)
    with pytest.raises(OSError), persistence.staged(out) as stage:
        for name in ("mpc.npz", "apc.npz", "combined.npz"):
            persistence.save_model(None, stage / name)
    assert [p.name for p in tmp_path.iterdir()] == ["models"]
    assert [p.name for p in out.iterdir()] == ["apc.npz"]
    assert (out / "apc.npz").read_bytes() == b"earlier"


def _first_order(gain: float, pole: float) -> NarxModel:
    """y[k] = pole y[k-1] + gain u[k-1] as a one-unit network in its linear range, limited to
    +-1.5 as the rig limits its models to the training range."""
    s = DelayStructure(1, 0, 1, 1)
    norm = Normalisation(np.array([0.0]), np.array([1.0]), 0.0, 1.0)
    # sigmoid(x) ~ 0.5 + x / 4 near 0: w2 = 4 / scale, W1 = scale * (pole, gain), b2 = -w2 / 2
    scale = 1e-3
    theta = np.array([scale * pole, scale * gain, 0.0, 4.0 / scale, -2.0 / scale])
    return NarxModel.from_theta(theta, 1, s, norm, STEP_S, (-1.5, 1.5))


def test_checks_use_the_held_out_part_of_the_training_record():
    assert held_out_segment(100, 0.2) == slice(80, 100)
    assert held_out_segment(100, 0.0) == slice(0, 100)
    rng = np.random.default_rng(3)
    u = np.repeat(rng.uniform(-1, 1, 40), 25)
    y = np.zeros(len(u))
    for k in range(1, len(u)):
        y[k] = 0.8 * y[k - 1] + 0.2 * u[k - 1]
    assert check_network(_first_order(0.2, 0.8), u, y, 0.2) is None
    wrong = check_network(_first_order(-0.2, 0.8), u, y, 0.2)
    assert wrong is not None and wrong.check == "held_out_fit"
    assert "held-out last 20 % of its training record" in wrong.reason
    running_away = check_network(_first_order(0.2, 1.2), u, y, 0.2)
    assert running_away is not None and running_away.check == "settles"


def test_csv_of_pure_noise_exits_non_zero_and_writes_nothing(tmp_path, capsys):
    rng = np.random.default_rng(4)
    rows = "".join(f"{a:.4f},{b:.4f}\n" for a, b in rng.uniform(0, 1, (400, 2)))
    path = tmp_path / "noise.csv"
    path.write_text("u,y\n" + rows)
    out = tmp_path / "out"
    args = ["--u", "u", "--y", "y", "--dt", "1", "--hidden", "2", "--restarts", "1", "--mode"]
    code = main(
        ["identify", "--csv", str(path), *args, "one_step", "--no-baselines", "-o", str(out)]
    )
    err = capsys.readouterr().err.strip()
    assert code == 1 and len(err.splitlines()) == 1 and "the RNN (model.npz) failed" in err
    assert not out.exists()


def test_save_refuses_rejected_networks_unless_asked(tmp_path):
    """Every caller of the identifier's save (rig identify, rig demo) gets the gate."""
    from rig.ident.acceptance import QualityGateError
    from rig.ident.evaluation import Identified
    from rig.ident.modelfile import Rejection

    why = Rejection("settles", "its free run does not settle at held inputs")
    result = Identified({}, {}, {}, [], rejected={RecordKind.APC: why})
    with pytest.raises(QualityGateError, match=r"the APC RNN \(apc.npz\) failed the 'settles'"):
        persistence.save(result, tmp_path / "models")
    assert not list(tmp_path.iterdir())


def test_a_network_with_a_second_fixed_point_fails_the_unique_steady_state_check():
    """y+ = 2 sigmoid(8 y - 4) - 1 settles at about -1 from below and +1 from above."""
    structure = DelayStructure(1, 1, 1, 1)
    identity = Normalisation(np.array([0.0]), np.array([1.0]), 0.0, 1.0)
    theta = np.array([8.0, 0.0, 0.0, -4.0, 2.0, -1.0])  # W1 (lag, two input taps), b1, w2, b2
    bistable = NarxModel.from_theta(theta, 1, structure, identity, STEP_S, None)
    rng = np.random.default_rng(0)
    u = rng.uniform(-1.0, 1.0, 400)
    y = bistable.simulate(u, np.array([1.0, 1.0]))
    y = np.concatenate([y, -y])  # the record visits both levels
    u = np.concatenate([u, u])
    assert check_network(bistable, u, y, 0.0, floor_percent=-1e9) is None  # it settles
    rejection = check_network(bistable, u, y, 0.0, floor_percent=-1e9, unique=True)
    assert rejection is not None and rejection.check == "unique_steady_state"
