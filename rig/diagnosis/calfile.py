"""The detector's calibration as a model file: one more family of :mod:`rig.ident.modelfile`.

A calibration is stored as ``diagnosis.npz`` in the models directory it was fitted for,
written and read by the model file code (:func:`rig.ident.modelfile.save_model` and
:func:`~rig.ident.modelfile.load_model`): the file, its JSON header and every array are
bounded before they are inflated, nothing is unpickled, and the arrays are checksummed.
The header holds the format ``version``, the bin edges, the windows, the thresholds, the
training hours, the stated false-alarm rate, the sources and the fingerprint of the models;
the arrays are the per-bin means and standard deviations and (version 2 with ``per_bin``)
the per-bin thresholds. A file without ``version`` is version 1: global thresholds, no
activity bins and no baseline window, as the detector ran before version 2; versions 1 and 2
have no frozen-measurement check (``frozen_steps``, version 3), versions 1-3 no line-pressure
test (``line_na``, ``line_nb``, ``h3`` and the arrays ``line_theta``, ``mean3``, ``std3`` and,
with ``per_bin``, ``h3_bin``: version 4, ``line_na`` > 0). Every field is
checked here, so a file that loads is one the detector can run; a bad one is one
:class:`~rig.errors.ModelFileError` naming the file and the field.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from itertools import pairwise
from pathlib import Path
from typing import Any

import numpy as np

from rig.diagnosis.detector import (
    CALIBRATION_KIND,
    CALIBRATION_VERSION,
    MAX_LINE_ORDER,
    Calibration,
)
from rig.errors import ModelFileError
from rig.ident.modelfile import (
    checked_int,
    checked_real,
    checked_reals,
    field_error,
    load_model,
    register_family,
    save_model,
)

#: The calibration's file name in a models directory.
CALIBRATION_FILE = "diagnosis.npz"
#: Bounds of the header's sizes (they size the arrays and the detector's state).
MAX_EDGES = 64
MAX_WINDOW = 10_000
MAX_SOURCES = 10_000
ARRAYS = ("mean1", "std1", "mean2", "std2")
#: The per-bin thresholds, from version 2 on.
THRESHOLD_ARRAYS = ("h1_bin", "h2_bin")
#: The line-pressure test's arrays (version 4 with ``line_na`` > 0), the bound of their values
#: (bar, and coefficients on bar and duty fractions) and the least standard deviation (bar;
#: :func:`~rig.diagnosis.detector.calibrate` floors it at 1e-6).
LINE_ARRAYS = ("line_theta", "mean3", "std3")
MAX_LINE_VALUE = 1e6
MIN_LINE_STD = 1e-9
SHA256 = re.compile(r"^[0-9a-f]{64}$")


def _edges(header: Mapping[str, Any], name: str, least: int = 1) -> list[float]:
    value = header.get(name)
    if not isinstance(value, list) or not least <= len(value) <= MAX_EDGES:
        raise field_error(name, f"must be a list of {least} to {MAX_EDGES} real numbers")
    edges = [float(x) for x in checked_reals(value, len(value), name)]
    if any(b <= a for a, b in pairwise(edges)):
        raise field_error(name, "must be strictly increasing")
    return edges


def _version(header: Mapping[str, Any]) -> int:
    """The header's format version (1 when it states none, as version 1 files do)."""
    if "version" not in header:
        return 1
    return checked_int(header.get("version"), "version", 1, CALIBRATION_VERSION)


def _per_bin(header: Mapping[str, Any]) -> bool:
    """Whether the file holds per-bin thresholds (version 2 and ``per_bin`` true)."""
    if _version(header) < 2:
        return False
    value = header.get("per_bin")
    if not isinstance(value, bool):
        raise field_error("per_bin", "must be true or false")
    return value


def _line_orders(header: Mapping[str, Any]) -> tuple[int, int]:
    """The line-pressure test's ``(line_na, line_nb)``: ``(0, 0)`` (off) before version 4."""
    if _version(header) < 4:
        return 0, 0
    na = checked_int(header.get("line_na"), "line_na", 0, MAX_LINE_ORDER)
    nb = checked_int(header.get("line_nb"), "line_nb", 1 if na else 0, MAX_LINE_ORDER)
    return na, nb


def _activity_edges(header: Mapping[str, Any]) -> list[float]:
    """The activity bin edges: none in version 1, a list (maybe empty) from version 2 on."""
    return _edges(header, "activity_edges", least=0) if _version(header) >= 2 else []


class CalibrationFamily:
    """The :class:`~rig.ident.modelfile.ModelFamily` of :class:`Calibration`."""

    kind = CALIBRATION_KIND

    def header(self, model: Calibration) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "version": CALIBRATION_VERSION,
            "edges": list(model.edges),
            "temp_edges": list(model.temp_edges),
            "activity_edges": list(model.activity_edges),
            "h1": model.h1,
            "h2": model.h2,
            "w1": model.w1,
            "w2": model.w2,
            "w0": model.w0,
            "frozen_steps": model.frozen_steps,
            "line_na": model.line_na,
            "line_nb": model.line_nb,
            "h3": model.h3 if model.line_test else None,
            "per_bin": model.per_bin,
            "training_hours": model.training_hours,
            "target_per_hour": model.target_per_hour,
            "sources": list(model.sources),
            "model_sha256": model.model_sha256,
        }

    def arrays(self, model: Calibration) -> dict[str, np.ndarray]:
        arrays = {name: np.asarray(getattr(model, name), dtype=np.float64) for name in ARRAYS}
        if model.per_bin:
            for name, values in zip(THRESHOLD_ARRAYS, model.thresholds(), strict=True):
                arrays[name] = np.asarray(values, dtype=np.float64)
        if model.line_test:
            for name in LINE_ARRAYS:
                arrays[name] = np.asarray(getattr(model, name), dtype=np.float64)
            if model.per_bin:
                arrays["h3_bin"] = np.asarray(model.line_thresholds(), dtype=np.float64)
        return arrays

    def shapes(self, header: Mapping[str, Any]) -> dict[str, tuple[int | str, ...]]:
        bins = (len(_edges(header, "edges")) + 1) * (len(_edges(header, "temp_edges")) + 1)
        bins *= len(_activity_edges(header)) + 1
        names = ARRAYS + (THRESHOLD_ARRAYS if _per_bin(header) else ())
        shapes: dict[str, tuple[int | str, ...]] = dict.fromkeys(names, (bins,))
        na, nb = _line_orders(header)
        if na:
            shapes.update(
                dict.fromkeys(
                    ("mean3", "std3") + (("h3_bin",) if _per_bin(header) else ()), (bins,)
                )
            )
            shapes["line_theta"] = ((len(_edges(header, "temp_edges")) + 1) * (na + 2 * nb + 1),)
        return shapes

    def build(self, header: Mapping[str, Any], arrays: dict[str, np.ndarray]) -> Calibration:
        sources = header.get("sources")
        if (
            not isinstance(sources, list)
            or len(sources) > MAX_SOURCES
            or not all(isinstance(s, str) for s in sources)
        ):
            raise field_error("sources", f"must be a list of at most {MAX_SOURCES} strings")
        fingerprint = header.get("model_sha256")
        if not isinstance(fingerprint, str) or not SHA256.match(fingerprint):
            raise field_error("model_sha256", "must be the sha256 (64 hex digits) of the models")
        na, nb = _line_orders(header)
        for name in ("std1", "std2") + (("std3",) if na else ()):
            if not np.all(arrays[name] > 0):
                raise field_error(f"array {name}", "standard deviations must be positive")
        for name in LINE_ARRAYS if na else ():
            if not np.all(np.abs(arrays[name]) <= MAX_LINE_VALUE):
                raise field_error(f"array {name}", f"values must be within +-{MAX_LINE_VALUE:g}")
        if na and not np.all(arrays["std3"] >= MIN_LINE_STD):
            raise field_error(
                "array std3", f"standard deviations must be at least {MIN_LINE_STD:g}"
            )
        version = _version(header)
        thresholds: dict[str, list[float]] = {}
        for name in (THRESHOLD_ARRAYS + (("h3_bin",) if na else ())) if _per_bin(header) else ():
            values = arrays[name]
            if not np.all(np.isfinite(values) & (values > 0)):
                raise field_error(f"array {name}", "thresholds must be positive and finite")
            thresholds[name] = values.tolist()
        w2 = checked_int(header.get("w2"), "w2", 1, MAX_WINDOW)
        w0 = checked_int(header.get("w0"), "w0", 0, MAX_WINDOW - w2) if version >= 2 else 0
        frozen = header.get("frozen_steps")
        frozen_steps = checked_int(frozen, "frozen_steps", 0, MAX_WINDOW) if version >= 3 else 0
        line: dict[str, list[float]] = {}
        h3 = math.inf
        if na:
            line = {name: arrays[name].tolist() for name in LINE_ARRAYS}
            h3 = checked_real(header.get("h3"), "h3", positive=True)
        return Calibration(
            edges=_edges(header, "edges"),
            temp_edges=_edges(header, "temp_edges"),
            activity_edges=_activity_edges(header),
            mean1=arrays["mean1"].tolist(),
            std1=arrays["std1"].tolist(),
            mean2=arrays["mean2"].tolist(),
            std2=arrays["std2"].tolist(),
            h1=checked_real(header.get("h1"), "h1", positive=True),
            h2=checked_real(header.get("h2"), "h2", positive=True),
            w1=checked_int(header.get("w1"), "w1", 1, MAX_WINDOW),
            w2=w2,
            w0=w0,
            frozen_steps=frozen_steps,
            **thresholds,
            **line,
            line_na=na,
            line_nb=nb,
            h3=h3,
            training_hours=checked_real(
                header.get("training_hours"), "training_hours", positive=True
            ),
            target_per_hour=checked_real(
                header.get("target_per_hour"), "target_per_hour", positive=True
            ),
            sources=list(sources),
            model_sha256=fingerprint,
        )


register_family(CalibrationFamily())


def save_calibration(calibration: Calibration, path: str | Path) -> Path:
    """Write ``calibration`` to ``path`` through the model file writer (atomically)."""
    return save_model(calibration, path)


def load_calibration(path: str | Path) -> Calibration:
    """The calibration in ``path``, read and checked by the model loader.

    Raises :class:`~rig.errors.ModelFileError` naming the file (and the field) when it is
    missing, oversized, corrupt, not a calibration or has a bad field.
    """
    loaded: object = load_model(path)
    if not isinstance(loaded, Calibration):
        kind = getattr(loaded, "kind", type(loaded).__name__)
        raise ModelFileError(f"{path}: a {kind} model file, not a diagnosis calibration")
    return loaded
