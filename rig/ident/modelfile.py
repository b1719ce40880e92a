"""Model files: numpy arrays plus a JSON header in one ``.npz``; loading never runs code.

The archive holds the weight arrays and ``header``, a uint8 array of UTF-8 JSON:
format tag and version, the model family (``kind``), delays, normalisation, sample
time, output limits, the sha256 of the training data, metrics, rig version, and a
sha256 over the weight arrays. A combined model stores its parts' headers under
``parts`` and their arrays under ``mpc.``, ``apc.`` and (when it has one) ``coupled.``
prefixes. A model the identifier kept although a quality check failed carries
``"rejected": {"check": ..., "reason": ...}`` (absent for accepted models).

Families are looked up in :data:`MODEL_FAMILIES` by the header's ``kind`` (for
saving, by the model's ``kind``); a new family registers itself with
:func:`register_family` and needs no change here.

Loading bounds everything before it is inflated: the file size, the header's size,
and every member's uncompressed size (from the zip directory) against the shape the
header declares for it, within a total budget. Each member's ``.npy`` header is
parsed by hand: float64 only, the declared shape, never a pickle. Then the header is
checked field by field (finite reals, positive scales, consistent shapes), so a file
that loads is one the observer can run. Every failure is one
:class:`~rig.errors.ModelFileError` naming the file and the field.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import stat
import zipfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from rig import __version__
from rig.errors import ConfigError, ModelFileError
from rig.ident.baselines import ArxModel, HammersteinModel
from rig.ident.combined import CombinedModel
from rig.ident.delays import DelayModel, DelayStructure, Normalisation
from rig.ident.narx import NarxModel
from rig.ident.statespace import ARRAYS as SS_ARRAYS
from rig.ident.statespace import StateSpaceModel
from rig.vocab import COUPLED_PART, ModelKind

FORMAT = "rig-model"
FORMAT_VERSION = 1
SUFFIX = ".npz"

#: A model file larger than this is not opened (the shipped ones are 2-20 kB).
MAX_FILE_BYTES = 16 << 20
#: The JSON header may hold at most this many bytes.
MAX_HEADER_BYTES = 1 << 20
#: All members together may inflate to at most this many bytes.
MAX_INFLATED_BYTES = 32 << 20
#: Room for one member's ``.npy`` header (numpy writes 128 bytes for these arrays).
NPY_HEADER_MAX = 4096
#: Upper bounds of the declared delays and inputs (they size the arrays).
MAX_ORDER = 1000
MAX_INPUTS = 64

#: A shape as a family declares it: sizes, or names of free sizes that arrays share.
Shape = tuple[int | str, ...]


class SavableModel(Protocol):
    """Anything :func:`save_model` writes: a model of a registered family, found by ``kind``."""

    @property
    def kind(self) -> str:
        """The family's ``kind`` (:data:`MODEL_FAMILIES`)."""


class ModelFamily(Protocol):
    """How one family of models is written to, and read back from, a model file."""

    @property
    def kind(self) -> str:
        """The header's ``kind`` for this family."""

    def header(self, model: Any) -> dict[str, Any]:
        """The family's header fields for ``model`` (``kind`` included)."""

    def arrays(self, model: Any) -> dict[str, np.ndarray]:
        """The weight arrays of ``model`` by member name."""

    def shapes(self, header: Mapping[str, Any]) -> dict[str, Shape]:
        """Every member a file with ``header`` must hold, with its shape; checks the fields
        the shapes come from and raises :class:`ModelFileError` naming a bad one."""

    def build(self, header: Mapping[str, Any], arrays: dict[str, np.ndarray]) -> Any:
        """The model from a checked header and arrays of the declared shapes."""


#: The families that can be saved and loaded, by the header's ``kind``.
MODEL_FAMILIES: dict[str, ModelFamily] = {}


def register_family(family: ModelFamily) -> ModelFamily:
    """Make ``family`` loadable and savable under ``family.kind``; returns it."""
    MODEL_FAMILIES[str(family.kind)] = family
    return family


@dataclass(frozen=True)
class Rejection:
    """Why the identifier rejected a model it kept: the failed check's name and one line."""

    check: str
    reason: str

    def to_dict(self) -> dict[str, str]:
        return {"check": self.check, "reason": self.reason}

    @classmethod
    def from_header(cls, header: Mapping[str, Any]) -> Rejection | None:
        """The header's ``rejected`` mark, ``None`` for an accepted model."""
        mark = header.get("rejected")
        if mark is None:
            return None
        if not isinstance(mark, dict) or set(mark) != {"check", "reason"}:
            raise ModelFileError("field rejected: must be null or {check, reason}")
        for key in ("check", "reason"):
            if not isinstance(mark[key], str) or not mark[key]:
                raise ModelFileError(f"field rejected.{key}: must be a non-empty string")
        return cls(mark["check"], mark["reason"])


# -- checked header fields --------------------------------------------------------------
# The model loader's field readers: every family of the registry (this module's and those
# registered elsewhere, such as the diagnosis calibration) checks its header with them, so
# a bad field is reported the same way whatever the file.


def field_error(field: str, problem: str) -> ModelFileError:
    """The :class:`ModelFileError` for header field ``field`` (e.g. ``parts.mpc.dt``):
    ``field FIELD: PROBLEM``; the loader prefixes the file's path."""
    return ModelFileError(f"field {field}: {problem}")


def _typename(value: Any) -> str:
    return type(value).__name__


def _object(header: Mapping[str, Any], key: str, field: str) -> dict[str, Any]:
    value = header.get(key)
    if not isinstance(value, dict):
        raise field_error(field, f"must be an object, got {_typename(value)}")
    return value


def checked_real(value: Any, field: str, positive: bool = False) -> float:
    """``value`` of header field ``field`` as a float: a finite JSON number (not a bool),
    above 0 if ``positive``; else :func:`field_error`."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise field_error(field, f"must be a real number, got {_typename(value)}")
    if not math.isfinite(value):
        raise field_error(field, f"must be finite, got {value}")
    if positive and value <= 0:
        raise field_error(field, f"must be positive, got {value}")
    return float(value)


def checked_int(value: Any, field: str, lo: int, hi: int) -> int:
    """``value`` of header field ``field`` as an int: a JSON integer (not a bool) in
    ``lo..hi``; else :func:`field_error`."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise field_error(field, f"must be an integer, got {_typename(value)}")
    if not lo <= value <= hi:
        raise field_error(field, f"must be in {lo}..{hi}, got {value}")
    return value


def checked_reals(value: Any, n: int, field: str, positive: bool = False) -> np.ndarray:
    """``value`` of header field ``field`` as a float array: a list of exactly ``n`` numbers,
    each checked by :func:`checked_real` (named ``FIELD[i]``); else :func:`field_error`."""
    if not isinstance(value, list) or len(value) != n:
        raise field_error(field, f"must be a list of {n} real numbers")
    return np.array([checked_real(v, f"{field}[{i}]", positive) for i, v in enumerate(value)])


def _structure(header: Mapping[str, Any], prefix: str) -> DelayStructure:
    d = _object(header, "structure", prefix + "structure")
    known = {
        "na": (1, MAX_ORDER),
        "nb": (0, MAX_ORDER),
        "nk": (1, MAX_ORDER),
        "n_u": (1, MAX_INPUTS),
    }
    unknown = set(d) - set(known)
    if unknown:
        raise field_error(
            prefix + "structure", f"unknown keys {', '.join(sorted(map(str, unknown)))}"
        )
    values = {}
    for key, (lo, hi) in known.items():
        if key not in d and key in ("nk", "n_u"):
            continue  # DelayStructure's defaults
        values[key] = checked_int(d.get(key), f"{prefix}structure.{key}", lo, hi)
    return DelayStructure(**values)


def _normalisation(header: Mapping[str, Any], n_u: int, prefix: str) -> Normalisation:
    field = prefix + "normalisation"
    d = _object(header, "normalisation", field)
    return Normalisation(
        checked_reals(d.get("u_mean"), n_u, field + ".u_mean"),
        checked_reals(d.get("u_std"), n_u, field + ".u_std", positive=True),
        checked_real(d.get("y_mean"), field + ".y_mean"),
        checked_real(d.get("y_std"), field + ".y_std", positive=True),
    )


def _limits(header: Mapping[str, Any], prefix: str) -> tuple[float, float] | None:
    field = prefix + "output_limits"
    value = header.get("output_limits")
    if value is None:
        return None
    lo, hi = checked_reals(value, 2, field)
    if not lo < hi:
        raise field_error(field, f"lower limit {lo} is not below the upper {hi}")
    return float(lo), float(hi)


def _meta(header: Mapping[str, Any], prefix: str) -> dict[str, Any]:
    value = header.get("meta")
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise field_error(prefix + "meta", f"must be an object, got {_typename(value)}")
    return value


# -- the delay-line families --------------------------------------------------------------


@dataclass(frozen=True)
class DelayFamily:
    """A family of :class:`~rig.ident.delays.DelayModel`: the shared header, its own arrays.

    ``shapes(structure)`` declares the arrays; ``build(structure, norm, dt, arrays, common)``
    makes the model (``common``: ``output_limits`` and ``meta``).
    """

    kind: str
    array_names: Callable[[Any], dict[str, np.ndarray]]
    declared: Callable[[DelayStructure], dict[str, Shape]]
    make: Callable[..., DelayModel]

    def header(self, model: DelayModel) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "structure": model.structure.to_dict(),
            "normalisation": model.norm.to_dict(),
            "dt": model.dt,
            "output_limits": None if model.output_limits is None else list(model.output_limits),
            "meta": model.meta,
        }

    def arrays(self, model: DelayModel) -> dict[str, np.ndarray]:
        return self.array_names(model)

    def shapes(self, header: Mapping[str, Any], prefix: str = "") -> dict[str, Shape]:
        return self.declared(_structure(header, prefix))

    def build(
        self, header: Mapping[str, Any], arrays: dict[str, np.ndarray], prefix: str = ""
    ) -> DelayModel:
        structure = _structure(header, prefix)
        norm = _normalisation(header, structure.n_u, prefix)
        dt = checked_real(header.get("dt"), prefix + "dt", positive=True)
        common = {"output_limits": _limits(header, prefix), "meta": _meta(header, prefix)}
        return self.make(structure, norm, dt, arrays, common)


register_family(
    DelayFamily(
        NarxModel.kind,
        lambda m: {"W1": m.W1, "b1": m.b1, "w2": m.w2, "b2": np.array([m.b2])},
        lambda s: {"W1": ("hidden", s.d), "b1": ("hidden",), "w2": ("hidden",), "b2": (1,)},
        lambda s, norm, dt, a, common: NarxModel(
            s, norm, dt, a["W1"], a["b1"], a["w2"], float(a["b2"][0]), **common
        ),
    )
)
register_family(
    DelayFamily(
        ArxModel.kind,
        lambda m: {"theta": m.theta, "c": np.array([m.c])},
        lambda s: {"theta": (s.d,), "c": (1,)},
        lambda s, norm, dt, a, common: ArxModel(
            s, norm, dt, a["theta"], float(a["c"][0]), **common
        ),
    )
)
register_family(
    DelayFamily(
        HammersteinModel.kind,
        lambda m: {"theta": m.theta, "c": np.array([m.c]), "knots": m.knots, "gains": m.gains},
        lambda s: {
            "theta": (s.d,),
            "c": (1,),
            "knots": (s.n_u, "knots"),
            "gains": (s.n_u, "gains"),
        },
        lambda s, norm, dt, a, common: HammersteinModel(
            s, norm, dt, a["theta"], float(a["c"][0]), a["knots"], a["gains"], **common
        ),
    )
)


def _ss_shapes(s: DelayStructure) -> dict[str, Shape]:
    """The state-space arrays: free sizes ``states``, ``encoder`` and ``hidden`` units."""
    shapes: dict[str, Shape] = {
        "E": ("states", s.d),
        "V1": ("encoder", s.d),
        "c1": ("encoder",),
        "V2": ("states", "encoder"),
        "c2": ("states",),
        "A": ("states", "states"),
        "B": ("states", s.n_u),
        "W1x": ("hidden", "states"),
        "W1u": ("hidden", s.n_u),
        "b1": ("hidden",),
        "W2": ("states", "hidden"),
        "b2": ("states",),
        "C": ("states",),
        "y0": (1,),
    }
    assert tuple(shapes) == SS_ARRAYS, "every state-space array is declared"
    return shapes


register_family(
    DelayFamily(
        StateSpaceModel.kind,
        lambda m: dict(m.weights),
        _ss_shapes,
        lambda s, norm, dt, a, common: StateSpaceModel(s, norm, dt, a, **common),
    )
)


# -- the combined model -------------------------------------------------------------------

#: A combined model's parts, in the order they are stored.
PARTS = (ModelKind.MPC.value, ModelKind.APC.value, COUPLED_PART)


class CombinedFamily:
    """The combined model: its parts' headers under ``parts``, their arrays under ``PART.``."""

    kind = ModelKind.COMBINED.value

    def _parts(self, model: CombinedModel) -> dict[str, DelayModel]:
        found = dict(zip(PARTS, (model.mpc, model.apc, model.coupled), strict=True))
        return {name: part for name, part in found.items() if part is not None}

    def header(self, model: CombinedModel) -> dict[str, Any]:
        parts = {name: family_of(part).header(part) for name, part in self._parts(model).items()}
        return {"kind": self.kind, "parts": parts, "meta": model.meta}

    def arrays(self, model: CombinedModel) -> dict[str, np.ndarray]:
        return {
            f"{name}.{key}": value
            for name, part in self._parts(model).items()
            for key, value in family_of(part).arrays(part).items()
        }

    def _part_headers(self, header: Mapping[str, Any]) -> dict[str, tuple[DelayFamily, dict]]:
        parts = _object(header, "parts", "parts")
        unknown = set(parts) - set(PARTS)
        if unknown:
            raise field_error("parts", f"unknown parts {', '.join(sorted(map(str, unknown)))}")
        for needed in PARTS[:2]:
            if needed not in parts:
                raise ModelFileError(f"combined model lacks its {needed.upper()} part")
        found: dict[str, tuple[DelayFamily, dict]] = {}
        for name in PARTS:
            if name not in parts:
                continue
            part = _object(parts, name, f"parts.{name}")
            kind = part.get("kind")
            family = MODEL_FAMILIES.get(kind) if isinstance(kind, str) else None
            if not isinstance(family, DelayFamily):
                raise field_error(f"parts.{name}.kind", f"unknown delay-model kind {kind!r}")
            found[name] = (family, part)
        return found

    def shapes(self, header: Mapping[str, Any]) -> dict[str, Shape]:
        shapes: dict[str, Shape] = {}
        for name, (family, part) in self._part_headers(header).items():
            for key, shape in family.shapes(part, f"parts.{name}.").items():
                # Free sizes are per part: the MPC's hidden units are not the APC's.
                shapes[f"{name}.{key}"] = tuple(
                    f"{name}.{s}" if isinstance(s, str) else s for s in shape
                )
        return shapes

    def build(self, header: Mapping[str, Any], arrays: dict[str, np.ndarray]) -> CombinedModel:
        built = {
            name: family.build(
                part,
                {k.split(".", 1)[1]: v for k, v in arrays.items() if k.startswith(name + ".")},
                f"parts.{name}.",
            )
            for name, (family, part) in self._part_headers(header).items()
        }
        return CombinedModel(
            built[ModelKind.MPC.value],
            built[ModelKind.APC.value],
            meta=_meta(header, ""),
            coupled=built.get(COUPLED_PART),
        )


register_family(CombinedFamily())


def family_of(model: Any) -> ModelFamily:
    """The registered family that saves ``model`` (by its ``kind``)."""
    family = MODEL_FAMILIES.get(str(getattr(model, "kind", "")))
    if family is None:
        raise ModelFileError(f"cannot save a model of type {type(model).__name__}")
    return family


# -- writing ------------------------------------------------------------------------------


def _checksum(arrays: Mapping[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        h.update(name.encode())
        h.update(np.ascontiguousarray(arrays[name], dtype=np.float64).tobytes())
    return h.hexdigest()


def save_model(
    model: SavableModel,
    path: str | os.PathLike,
    rejected: Rejection | None = None,
) -> Path:
    """Write ``model`` to ``path`` (``.npz``), atomically (temporary file, then rename).

    ``model`` is of any registered family (the identifier's models, a diagnosis
    calibration); another is a :class:`ModelFileError`.

    ``rejected`` marks a model kept although the identifier's check ``rejected.check``
    failed: :func:`load_model` then refuses it unless asked to accept it.
    """
    path = Path(path)
    family = family_of(model)
    arrays = {k: np.asarray(v, dtype=np.float64) for k, v in family.arrays(model).items()}
    header = family.header(model)
    if rejected is not None:
        header["rejected"] = rejected.to_dict()
    header.update(
        format=FORMAT,
        format_version=FORMAT_VERSION,
        rig_version=__version__,
        arrays_sha256=_checksum(arrays),
    )
    blob = json.dumps(header, sort_keys=True, allow_nan=True).encode()
    buffer = io.BytesIO()
    np.savez(buffer, header=np.frombuffer(blob, dtype=np.uint8), **arrays)  # type: ignore[arg-type]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(buffer.getvalue())
    os.replace(tmp, path)
    return path


# -- reading ------------------------------------------------------------------------------


def _open_archive(path: Path) -> zipfile.ZipFile:
    try:
        info = os.stat(path)
    except FileNotFoundError:
        raise ModelFileError(f"{path}: model file not found") from None
    except OSError as exc:
        raise ModelFileError(f"{path}: cannot read ({exc.strerror})") from None
    if stat.S_ISDIR(info.st_mode):
        raise ModelFileError(f"{path}: is a directory, not a model file")
    if not stat.S_ISREG(info.st_mode):
        raise ModelFileError(f"{path}: not a regular file")
    if info.st_size > MAX_FILE_BYTES:
        raise ModelFileError(
            f"{path}: {info.st_size} bytes, more than a model file may have ({MAX_FILE_BYTES})"
        )
    try:
        return zipfile.ZipFile(path)
    except (OSError, zipfile.BadZipFile, ValueError, EOFError) as exc:
        raise ModelFileError(f"{path}: not a readable model file ({exc})") from None


def _members(archive: zipfile.ZipFile) -> dict[str, zipfile.ZipInfo]:
    members: dict[str, zipfile.ZipInfo] = {}
    for info in archive.infolist():
        if not info.filename.endswith(".npy"):
            raise ModelFileError(f"member {info.filename!r}: not a .npy array")
        name = info.filename[: -len(".npy")]
        if name in members:
            raise ModelFileError(f"member {info.filename!r}: present twice")
        members[name] = info
    if "header" not in members:
        raise ModelFileError("no header: not a rig model file")
    total = sum(info.file_size for info in members.values())
    if total > MAX_INFLATED_BYTES:
        raise ModelFileError(
            f"members would inflate to {total} bytes, more than a model may ({MAX_INFLATED_BYTES})"
        )
    return members


def _read_npy(
    archive: zipfile.ZipFile, info: zipfile.ZipInfo, dtype: str, field: str
) -> tuple[np.ndarray, tuple[int, ...]]:
    """One member as a flat array of ``dtype`` and its shape, never reading past its size."""
    with archive.open(info) as file:
        try:
            version = np.lib.format.read_magic(file)
            if version == (1, 0):
                shape, fortran, found = np.lib.format.read_array_header_1_0(
                    file, max_header_size=NPY_HEADER_MAX
                )
            else:
                shape, fortran, found = np.lib.format.read_array_header_2_0(
                    file, max_header_size=NPY_HEADER_MAX
                )
        except ValueError as exc:
            raise field_error(field, f"not a .npy array ({exc})") from None
        if found != np.dtype(dtype):
            raise field_error(field, f"dtype {found}, must be {np.dtype(dtype)}")
        count = math.prod(shape)
        nbytes = count * np.dtype(dtype).itemsize
        if nbytes > info.file_size:
            raise field_error(field, f"shape {shape} needs more bytes than the member holds")
        data = file.read(nbytes)
        if len(data) != nbytes:
            raise field_error(field, "truncated")
    flat = np.frombuffer(data, dtype=dtype)
    if fortran:
        flat = flat.reshape(shape, order="F").reshape(-1)
    return flat, tuple(shape)


def _read_header(archive: zipfile.ZipFile, members: dict[str, zipfile.ZipInfo]) -> dict[str, Any]:
    info = members["header"]
    if info.file_size > MAX_HEADER_BYTES + NPY_HEADER_MAX:
        raise field_error("header", f"{info.file_size} bytes, more than {MAX_HEADER_BYTES}")
    blob, shape = _read_npy(archive, info, "|u1", "header")
    if len(shape) != 1:
        raise field_error("header", f"must be a 1-D byte array, has shape {shape}")
    try:
        header = json.loads(blob.tobytes().decode())
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise ModelFileError(f"header is not valid JSON ({type(exc).__name__})") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise ModelFileError("not a rig model file (format tag missing)")
    if header.get("format_version") != FORMAT_VERSION:
        raise ModelFileError(
            f"model format version {header.get('format_version')!r}, "
            f"this rig reads {FORMAT_VERSION}"
        )
    return header


def _read_arrays(
    archive: zipfile.ZipFile, members: dict[str, zipfile.ZipInfo], shapes: dict[str, Shape]
) -> dict[str, np.ndarray]:
    names = set(members) - {"header"}
    missing, extra = sorted(set(shapes) - names), sorted(names - set(shapes))
    if missing:
        raise ModelFileError(f"model lacks arrays {', '.join(missing)}")
    if extra:
        raise ModelFileError(f"unexpected arrays {', '.join(extra)}")
    sizes: dict[str, int] = {}
    arrays = {}
    for name, declared in shapes.items():
        field = f"array {name}"
        info = members[name]
        if all(isinstance(s, int) for s in declared):
            allowed = NPY_HEADER_MAX + 8 * math.prod(int(s) for s in declared)
            if info.file_size > allowed:
                raise field_error(
                    field, f"{info.file_size} bytes, its shape {declared} allows {allowed}"
                )
        flat, shape = _read_npy(archive, info, "<f8", field)
        if len(shape) != len(declared):
            raise field_error(
                field, f"shape {shape}, the header declares {len(declared)} dimensions"
            )
        for got, want in zip(shape, declared, strict=True):
            if isinstance(want, str):
                want = sizes.setdefault(want, got)
            if got != want:
                raise field_error(field, f"shape {shape} does not match the header's delays")
        if not np.all(np.isfinite(flat)):
            raise field_error(field, "non-finite weights")
        arrays[name] = flat.reshape(shape)
    return arrays


def read_header(path: str | os.PathLike) -> dict[str, Any]:
    """The checked JSON header of the model file at ``path`` (format and version), bounded."""
    path = Path(path)
    try:
        with _open_archive(path) as archive:
            return _read_header(archive, _members(archive))
    except ModelFileError as exc:
        raise _named(path, exc) from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, RuntimeError) as exc:
        raise ModelFileError(f"{path}: not a readable model file ({exc})") from None


def _named(path: Path, exc: ModelFileError) -> ModelFileError:
    text = str(exc)
    return exc if text.startswith(f"{path}: ") else ModelFileError(f"{path}: {text}")


def load_model(path: str | os.PathLike, allow_rejected: bool = False) -> DelayModel | CombinedModel:
    """Read a model file written by :func:`save_model`.

    Raises :class:`~rig.errors.ModelFileError` naming the file (and the field) for anything
    that is missing, oversized, corrupt, of another format version, inconsistent, or, unless
    ``allow_rejected``, marked rejected by the identifier.
    """
    path = Path(path)
    try:
        with _open_archive(path) as archive:
            members = _members(archive)
            header = _read_header(archive, members)
            rejection = Rejection.from_header(header)
            if rejection is not None and not allow_rejected:
                raise ModelFileError(
                    f"rejected by the identifier's {rejection.check} check "
                    f"({rejection.reason}); not loaded"
                )
            kind = header.get("kind")
            family = MODEL_FAMILIES.get(kind) if isinstance(kind, str) else None
            if family is None:
                raise field_error("kind", f"unknown model kind {kind!r}")
            arrays = _read_arrays(archive, members, family.shapes(header))
        if header.get("arrays_sha256") != _checksum(arrays):
            raise ModelFileError(
                "weights do not match the header checksum (file corrupt or edited)"
            )
        return family.build(header, arrays)
    except ModelFileError as exc:
        raise _named(path, exc) from None
    except ConfigError as exc:
        raise ModelFileError(f"{path}: inconsistent model file ({exc})") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, RuntimeError) as exc:
        # RuntimeError: an encrypted member; NotImplementedError derives from it.
        raise ModelFileError(f"{path}: not a readable model file ({exc})") from None
