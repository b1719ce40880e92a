"""Model files that are tampered with, oversized or rejected, and the family registry."""

from __future__ import annotations

import io
import json
import tracemalloc
import zipfile
from pathlib import Path

import numpy as np
import pytest

from rig import MODELS_DIR
from rig.errors import ModelFileError
from rig.ident import ArxModel, CombinedModel, DelayStructure, NarxModel, Normalisation
from rig.ident.modelfile import (
    MAX_INFLATED_BYTES,
    MODEL_FAMILIES,
    DelayFamily,
    Rejection,
    load_model,
    read_header,
    register_family,
    save_model,
)
from rig.observer import load_observer_model
from rig.vocab import COUPLED_PART, ModelKind


def narx(seed: int = 0, n_u: int = 1) -> NarxModel:
    rng = np.random.default_rng(seed)
    s = DelayStructure(2, 1, 1, n_u)
    norm = Normalisation(np.full(n_u, 50.0), np.full(n_u, 20.0), 3.0, 2.0)
    return NarxModel(
        s,
        norm,
        0.01,
        rng.normal(0, 0.3, (3, s.d)),
        rng.normal(0, 0.1, 3),
        rng.normal(0, 0.5, 3),
        0.0,
    )


def combined() -> CombinedModel:
    return CombinedModel(narx(1), narx(2), coupled=narx(3, n_u=2))


def members(path: Path) -> tuple[dict, dict[str, np.ndarray]]:
    with np.load(path, allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    return json.loads(arrays.pop("header").tobytes()), arrays


def write(path: Path, header: dict, arrays: dict[str, np.ndarray], fix_checksum=True) -> Path:
    """An archive as save_model writes it, from an edited header and edited arrays (the
    checksum made to match, where the arrays are real: a tamperer can do that too)."""
    if fix_checksum and all(a.dtype.kind == "f" for a in arrays.values()):
        from rig.ident.modelfile import _checksum

        header["arrays_sha256"] = _checksum(arrays)
    blob = json.dumps(header).encode()
    np.savez(path, header=np.frombuffer(blob, np.uint8), **arrays)
    return path


def edited(tmp_path: Path, model, edit_header=None, edit_arrays=None, name="edited.npz") -> Path:
    header, arrays = members(save_model(model, tmp_path / "source.npz"))
    if edit_header:
        edit_header(header)
    if edit_arrays:
        edit_arrays(arrays)
    return write(tmp_path / name, header, arrays)


def one_line(exc: pytest.ExceptionInfo, path: Path, *needles: str) -> str:
    text = str(exc.value)
    assert "\n" not in text and text.startswith(f"{path}: "), text
    for needle in needles:
        assert needle in text, text
    return text


# -- 16.3: a zero standard deviation passed the checks and killed the observer on reload ----


def test_a_zero_input_standard_deviation_is_refused_naming_the_field(tmp_path):
    def zero(h):
        h["normalisation"]["u_std"] = [0.0]

    path = edited(tmp_path, narx(), zero)
    with pytest.raises(ModelFileError) as exc:
        load_model(path)
    one_line(exc, path, "normalisation.u_std[0]", "positive")


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (lambda h: h["parts"][ModelKind.MPC.value]["normalisation"].update(y_std=0.0), "y_std"),
        (lambda h: h["parts"][COUPLED_PART]["normalisation"].update(u_std=[1.0, -2.0]), "u_std[1]"),
        (lambda h: h["parts"][ModelKind.APC.value].update(dt=0), "parts.apc.dt"),
        (lambda h: h["parts"][ModelKind.APC.value].update(dt=float("nan")), "parts.apc.dt"),
        (lambda h: h["parts"][ModelKind.APC.value]["structure"].update(na=True), "structure.na"),
        (lambda h: h["parts"][ModelKind.APC.value]["structure"].update(nb=10**9), "structure.nb"),
    ],
)
def test_bad_scales_and_delays_of_a_combined_part_are_refused(tmp_path, edit, field):
    path = edited(tmp_path, combined(), edit)
    with pytest.raises(ModelFileError) as exc:
        load_observer_model(path)
    one_line(exc, path, field)


# -- 16.11: tampered headers and weights ----------------------------------------------------


def test_parts_as_a_list_is_a_one_line_error(tmp_path):
    def as_list(h):
        h["parts"][ModelKind.MPC.value] = [h["parts"][ModelKind.MPC.value]]

    path = edited(tmp_path, combined(), as_list)
    with pytest.raises(ModelFileError) as exc:
        load_model(path)
    one_line(exc, path, "field parts.mpc", "must be an object")


@pytest.mark.parametrize(
    ("value", "dtype"),
    [
        (lambda a: a.astype(str), "<U"),
        (lambda a: a + 0j, "complex128"),
        (lambda a: a.astype(np.float32), "float32"),
        (lambda a: a.astype(">f8"), ">f8"),
    ],
)
def test_weights_other_than_float64_are_refused(tmp_path, value, dtype):
    def change(arrays):
        arrays["W1"] = value(arrays["W1"])

    path = edited(tmp_path, narx(), edit_arrays=change)
    with pytest.raises(ModelFileError) as exc:
        load_model(path)
    one_line(exc, path, "array W1", "dtype", dtype, "float64")


def test_non_finite_weights_are_refused(tmp_path):
    def nan(arrays):
        arrays["coupled.w2"][1] = np.nan

    path = edited(tmp_path, combined(), edit_arrays=nan)
    with pytest.raises(ModelFileError) as exc:
        load_model(path)
    one_line(exc, path, "array coupled.w2", "non-finite")


@pytest.mark.parametrize(
    ("limits", "needle"),
    [
        ([float("nan"), 9.0], "output_limits[0]: must be finite"),
        ([0.0, float("inf")], "output_limits[1]: must be finite"),
        ([5.0, 1.0], "not below"),
        ([1.0], "list of 2"),
        ("high", "list of 2"),
    ],
)
def test_bad_output_limits_are_refused(tmp_path, limits, needle):
    path = edited(tmp_path, narx(), lambda h: h.update(output_limits=limits))
    with pytest.raises(ModelFileError) as exc:
        load_model(path)
    one_line(exc, path, needle)


def test_arrays_of_the_wrong_shape_or_missing_or_extra_are_refused(tmp_path):
    cases = {
        "shape.npz": lambda a: a.update(b1=np.zeros(4)),
        "missing.npz": lambda a: a.pop("w2"),
        "extra.npz": lambda a: a.update(bonus=np.zeros(2)),
        "dims.npz": lambda a: a.update(b2=np.zeros((1, 1))),
    }
    for name, change in cases.items():
        path = edited(tmp_path, narx(), edit_arrays=change, name=name)
        with pytest.raises(ModelFileError) as exc:
            load_model(path)
        one_line(exc, path)


def test_a_header_that_is_not_json_or_too_deep_is_a_one_line_error(tmp_path):
    for name, blob in {"text.npz": b"\xff\xfe", "deep.npz": b"[" * 100_000}.items():
        path = tmp_path / name
        np.savez(path, header=np.frombuffer(blob, np.uint8))
        with pytest.raises(ModelFileError) as exc:
            load_model(path)
        one_line(exc, path, "header is not valid JSON")


# -- 16.6: decompression bombs ----------------------------------------------------------------


def bomb(path: Path, header: dict, arrays: dict[str, np.ndarray], big: str, elements: int) -> Path:
    """``arrays`` with member ``big`` replaced by ``elements`` zeros, deflated (about 1000:1)."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for name, value in {
            "header": np.frombuffer(json.dumps(header).encode(), np.uint8),
            **arrays,
        }.items():
            buffer = io.BytesIO()
            np.lib.format.write_array(buffer, np.zeros(elements) if name == big else value)
            archive.writestr(f"{name}.npy", buffer.getvalue())
    return path


@pytest.mark.parametrize("big", ["theta", "W1"])
def test_a_deflated_bomb_is_refused_before_it_is_inflated(tmp_path, big):
    """theta's size is declared by the delays; W1's hidden size is free, within the total budget."""
    from rig.ident import fit_arx

    rng = np.random.default_rng(0)
    model = (
        fit_arx(rng.uniform(0, 1, 200), rng.normal(0, 1, 200), 2, 1) if big == "theta" else narx()
    )
    header, arrays = members(save_model(model, tmp_path / "source.npz"))
    # theta: 8 MB, within the total budget but not its shape's; W1: twice the budget.
    elements = 1_000_000 if big == "theta" else (MAX_INFLATED_BYTES // 8) * 2
    path = bomb(tmp_path / "bomb.npz", header, arrays, big, elements)
    assert path.stat().st_size < 1 << 20
    tracemalloc.start()
    try:
        with pytest.raises(ModelFileError) as exc:
            load_model(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    one_line(exc, path, "its shape (4,) allows" if big == "theta" else "would inflate to")
    assert peak < 4 << 20, f"{peak} bytes allocated while refusing the bomb"


def test_an_oversized_file_is_refused_unopened(tmp_path):
    path = tmp_path / "huge.npz"
    with path.open("wb") as file:
        file.truncate(64 << 20)  # sparse: nothing written
    with pytest.raises(ModelFileError) as exc:
        load_model(path)
    one_line(exc, path, "more than a model file may have")


# -- issue 11 item 4: rejected models -----------------------------------------------------


def test_a_rejected_model_is_refused_naming_the_file_and_the_check(tmp_path):
    rejected = Rejection("free_run_fit", "free-run fit 41.2 % below the 80 % bar")
    path = save_model(combined(), tmp_path / "combined.npz", rejected=rejected)
    assert read_header(path)["rejected"] == {
        "check": "free_run_fit",
        "reason": "free-run fit 41.2 % below the 80 % bar",
    }
    assert Rejection.from_header(read_header(path)) == rejected
    for load in (load_model, load_observer_model):
        with pytest.raises(ModelFileError) as exc:
            load(path)
        one_line(exc, path, "rejected", "free_run_fit", "41.2 %")
    with pytest.raises(ModelFileError):
        load_observer_model(tmp_path)  # the directory holding it
    assert isinstance(load_model(path, allow_rejected=True), CombinedModel)
    accepted = save_model(combined(), tmp_path / "accepted.npz")
    assert "rejected" not in read_header(accepted)
    assert Rejection.from_header(read_header(accepted)) is None


@pytest.mark.parametrize("mark", ["yes", {"check": "fit"}, {"check": "", "reason": "x"}, [1]])
def test_a_malformed_rejection_mark_is_refused(tmp_path, mark):
    path = edited(tmp_path, narx(), lambda h: h.update(rejected=mark))
    with pytest.raises(ModelFileError) as exc:
        load_model(path, allow_rejected=True)
    one_line(exc, path, "field rejected")


# -- 15.4: the family registry ------------------------------------------------------------


class ScaledArx(ArxModel):
    """A family the loader has never heard of: ARX with its output scaled by a factor."""

    kind = "scaled-arx"

    def __init__(self, structure, norm, dt, theta, c, scale, output_limits=None, meta=None):
        super().__init__(structure, norm, dt, theta, c, output_limits, meta)
        self.scale = float(scale)

    def f_one(self, x):
        return self.scale * super().f_one(x)


def test_a_new_family_registers_itself_and_round_trips(tmp_path):
    assert {"narx", "arx", "hammerstein", ModelKind.COMBINED.value} <= set(MODEL_FAMILIES)
    register_family(
        DelayFamily(
            ScaledArx.kind,
            lambda m: {"theta": m.theta, "c": np.array([m.c]), "scale": np.array([m.scale])},
            lambda s: {"theta": (s.d,), "c": (1,), "scale": (1,)},
            lambda s, norm, dt, a, common: ScaledArx(
                s, norm, dt, a["theta"], a["c"][0], a["scale"][0], **common
            ),
        )
    )
    try:
        s = DelayStructure(2, 1, 1, 1)
        norm = Normalisation(np.array([0.0]), np.array([1.0]), 0.0, 1.0)
        model = ScaledArx(s, norm, 0.01, np.array([0.5, 0.1, 0.2, 0.1]), 0.0, 3.0)
        loaded = load_model(save_model(model, tmp_path / "scaled.npz"))
        assert type(loaded) is ScaledArx and loaded.scale == 3.0
        u, y = np.linspace(0, 1, 50), np.linspace(0, 1, 50)
        assert np.array_equal(loaded.simulate(u, y), model.simulate(u, y))
    finally:
        MODEL_FAMILIES.pop(ScaledArx.kind)


def test_a_model_of_an_unregistered_family_cannot_be_saved(tmp_path):
    with pytest.raises(ModelFileError, match="cannot save"):
        save_model(object(), tmp_path / "x.npz")  # type: ignore[arg-type]


def test_the_shipped_models_load_and_save_back_byte_identically(tmp_path):
    for path in sorted(MODELS_DIR.rglob("*.npz")):
        resaved = save_model(load_model(path), tmp_path / path.name)
        header, arrays = members(path)
        again, again_arrays = members(resaved)
        header.pop("rig_version"), again.pop("rig_version")
        assert header == again, path
        assert arrays.keys() == again_arrays.keys(), path
        for name in arrays:
            assert arrays[name].tobytes() == again_arrays[name].tobytes(), (path, name)
