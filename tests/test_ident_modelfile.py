"""Model files (safe npz + JSON header) and the combined MPC-APC model."""

import json
import zipfile

import numpy as np
import pytest

from rig.errors import ModelFileError
from rig.ident import (
    CombinedModel,
    NarxModel,
    TrainConfig,
    fit_arx,
    fit_hammerstein,
    load_model,
    save_model,
    train_narx,
)
from rig.ident.delays import DelayStructure, Normalisation
from rig.ident.modelfile import (
    MODEL_FAMILIES,
    checked_int,
    checked_real,
    checked_reals,
    field_error,
    register_family,
)


@pytest.fixture(scope="module")
def models():
    rng = np.random.default_rng(0)
    u = rng.uniform(0, 1, 600)
    y = np.convolve(np.tanh(3 * u), [0.2, 0.5, 0.3], mode="same")
    narx = train_narx(
        u, y, TrainConfig(na=2, nb=2, hidden=(3,), restarts=1, max_iter=15, progress=False)
    )
    return (
        {"narx": narx, "arx": fit_arx(u, y, 2, 2), "hammerstein": fit_hammerstein(u, y, 2, 2)},
        u,
        y,
    )


@pytest.mark.parametrize("kind", ["narx", "arx", "hammerstein"])
def test_round_trip(tmp_path, models, kind):
    found, u, y = models
    model = found[kind]
    path = save_model(model, tmp_path / f"{kind}.npz")
    loaded = load_model(path)
    assert type(loaded) is type(model) and loaded.kind == kind
    assert loaded.structure == model.structure and loaded.dt == model.dt
    assert loaded.meta["train_sha256"] == model.meta["train_sha256"]
    assert np.array_equal(loaded.simulate(u, y), model.simulate(u, y))
    with np.load(path, allow_pickle=False) as npz:
        header = json.loads(npz["header"].tobytes())
    assert header["format"] == "rig-model" and header["kind"] == kind and "rig_version" in header


def _part(level: float, dt=0.01) -> NarxModel:
    """A one-input NARX whose output is ``level + 0 * u`` (zero hidden weights)."""
    s = DelayStructure(2, 1, 1, 1)
    norm = Normalisation(np.array([0.0]), np.array([1.0]), 0.0, 1.0)
    return NarxModel(s, norm, dt, np.zeros((1, s.d)), np.zeros(1), np.zeros(1), level)


def test_combined_takes_the_lower_prediction_and_round_trips(tmp_path):
    rng = np.random.default_rng(1)
    # MPC: a constant saturation level of 6 bar; APC: a first-order lag on SOL duty.
    s = DelayStructure(1, 0, 1, 1)
    mpc = NarxModel(
        s,
        Normalisation(np.array([20.0]), np.array([10.0]), 0.0, 1.0),
        0.01,
        np.array([[0.0, 0.0]]),
        np.zeros(1),
        np.zeros(1),
        6.0,
    )
    apc = fit_arx(rng.uniform(0, 100, 400), np.zeros(400), 1, 0)
    apc.theta[:], apc.c = [0.9, 1.0], 0.0  # P[k] = 0.9 P[k-1] + z[k-1], z the normalised SOL duty
    combined = CombinedModel(mpc, apc, meta={"note": "test"})
    u = np.column_stack([np.full(200, 20.0), np.r_[np.zeros(100), np.full(100, 100.0)]])
    y = np.zeros(200)
    sim = combined.simulate(u, y)
    one = combined.predict(u, y)
    z = apc.norm.u(u[:, 1:])[:, 0]
    expected = np.zeros(200)
    for k in range(1, 200):  # the clutch sees the limited pressure, and so does the APC delay line
        expected[k] = min(0.9 * expected[k - 1] + z[k - 1], 6.0)
    assert np.allclose(sim, expected)
    assert sim.max() == pytest.approx(6.0) and sim.min() < 0
    # One step ahead from a measured zero pressure: APC's prediction, limited by the same level.
    assert np.allclose(one[1:], np.minimum(z[:-1], 6.0))
    path = save_model(combined, tmp_path / "combined.npz")
    loaded = load_model(path)
    assert isinstance(loaded, CombinedModel) and loaded.meta == {"note": "test"}
    assert np.array_equal(loaded.simulate(u, y), sim)
    p = loaded.predictor()
    for k in range(150):
        p.push(u[k], y[k])
    assert p.ready and p.predict_next() <= 6.0


def test_combined_rejects_wrong_parts():
    with pytest.raises(Exception, match="sample times"):
        CombinedModel(_part(6.0), _part(7.0, dt=0.02))


def test_missing_file(tmp_path):
    with pytest.raises(ModelFileError, match="not found"):
        load_model(tmp_path / "none.npz")


def test_garbage_and_truncated_files(tmp_path, models):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"this is not a zip")
    with pytest.raises(ModelFileError, match=r"bad.npz"):
        load_model(bad)
    good = save_model(models[0]["narx"], tmp_path / "good.npz")
    cut = tmp_path / "cut.npz"
    cut.write_bytes(good.read_bytes()[:-200])
    with pytest.raises(ModelFileError, match=r"cut.npz"):
        load_model(cut)


def test_pickled_content_is_refused(tmp_path):
    path = tmp_path / "pickle.npz"
    np.savez(path, header=np.array([{"format": "rig-model"}], dtype=object))
    with pytest.raises(ModelFileError, match=r"pickle.npz"):
        load_model(path)


def _rewrite(src, dst, header_edit=None, arrays_edit=None):
    with np.load(src, allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    header = json.loads(arrays.pop("header").tobytes())
    if header_edit:
        header_edit(header)
    if arrays_edit:
        arrays_edit(arrays)
    np.savez(dst, header=np.frombuffer(json.dumps(header).encode(), np.uint8), **arrays)
    return dst


def test_edited_and_mismatched_files(tmp_path, models):
    src = save_model(models[0]["narx"], tmp_path / "src.npz")

    def scale(a):
        a["W1"] = a["W1"] * 2

    with pytest.raises(ModelFileError, match="checksum"):
        load_model(_rewrite(src, tmp_path / "w.npz", arrays_edit=scale))
    with pytest.raises(ModelFileError, match="version"):
        load_model(
            _rewrite(src, tmp_path / "v.npz", header_edit=lambda h: h.update(format_version=99))
        )
    with pytest.raises(ModelFileError, match="kind"):
        load_model(_rewrite(src, tmp_path / "k.npz", header_edit=lambda h: h.update(kind="lstm")))

    def more_delays(h):
        h["structure"]["na"] = 5

    with pytest.raises(ModelFileError, match=r"m.npz.*delays"):
        load_model(_rewrite(src, tmp_path / "m.npz", header_edit=more_delays))
    with zipfile.ZipFile(tmp_path / "nohead.npz", "w") as z:
        z.writestr("W1.npy", b"")
    with pytest.raises(ModelFileError, match=r"nohead.npz"):
        load_model(tmp_path / "nohead.npz")


@pytest.mark.parametrize(
    ("read", "value", "message"),
    [
        (lambda v: checked_real(v, "h"), True, "field h: must be a real number, got bool"),
        (lambda v: checked_real(v, "h"), "1", "field h: must be a real number, got str"),
        (lambda v: checked_real(v, "h"), float("nan"), "field h: must be finite, got nan"),
        (lambda v: checked_real(v, "h", positive=True), 0, "field h: must be positive, got 0"),
        (lambda v: checked_int(v, "w", 1, 9), 2.0, "field w: must be an integer, got float"),
        (lambda v: checked_int(v, "w", 1, 9), False, "field w: must be an integer, got bool"),
        (lambda v: checked_int(v, "w", 1, 9), 10, "field w: must be in 1..9, got 10"),
        (lambda v: checked_reals(v, 2, "e"), [1.0], "field e: must be a list of 2 real numbers"),
        (lambda v: checked_reals(v, 2, "e", True), [1, -1], "field e[1]: must be positive, got -1"),
    ],
)
def test_the_field_readers_name_the_field_and_its_problem(read, value, message):
    with pytest.raises(ModelFileError) as refused:
        read(value)
    assert str(refused.value) == message


def test_the_field_readers_return_checked_values():
    assert checked_real(3, "h", positive=True) == 3.0 and type(checked_real(3, "h")) is float
    assert checked_int(4, "w", 1, 9) == 4
    assert checked_reals([1, 2.5], 2, "e").tolist() == [1.0, 2.5]
    assert str(field_error("parts.mpc.dt", "must be positive")) == (
        "field parts.mpc.dt: must be positive"
    )


class Gain:
    """A model of a family registered outside the model file module, like the calibration."""

    kind = "test-gain"

    def __init__(self, gain: float, taps: int) -> None:
        self.gain, self.taps = gain, taps


class GainFamily:
    kind = Gain.kind

    def header(self, model: Gain) -> dict:
        return {"kind": self.kind, "gain": model.gain, "taps": model.taps}

    def arrays(self, model: Gain) -> dict:
        return {"w": np.full(model.taps, model.gain)}

    def shapes(self, header) -> dict:
        return {"w": (checked_int(header.get("taps"), "taps", 1, 8),)}

    def build(self, header, arrays) -> Gain:
        return Gain(checked_real(header.get("gain"), "gain", positive=True), len(arrays["w"]))


def test_a_family_registered_elsewhere_checks_its_fields_with_the_public_readers(tmp_path):
    register_family(GainFamily())
    try:
        path = save_model(Gain(2.0, 3), tmp_path / "gain.npz")
        loaded = load_model(path)
        assert isinstance(loaded, Gain) and (loaded.gain, loaded.taps) == (2.0, 3)
        bad = _rewrite(path, tmp_path / "bad.npz", header_edit=lambda h: h.update(gain=-1.0))
        with pytest.raises(ModelFileError, match=r"bad\.npz: field gain: must be positive"):
            load_model(bad)
    finally:
        MODEL_FAMILIES.pop(Gain.kind)
