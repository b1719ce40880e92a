"""Model files: numpy arrays plus a JSON header in one ``.npz``; loading never runs code.

The archive holds the weight arrays and ``header``, a uint8 array of UTF-8 JSON:
format tag and version, model kind, delays, normalisation, sample time, output
limits, the sha256 of the training data, metrics, rig version, and a sha256 over
the weight arrays. It is read with ``numpy.load(allow_pickle=False)``, so a file
can carry numbers only. A combined model stores its parts under ``mpc.``, ``apc.``
and (when it has one) ``coupled.`` prefixes.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from rig import __version__
from rig.errors import ConfigError, ModelFileError
from rig.ident.baselines import ArxModel, HammersteinModel
from rig.ident.combined import CombinedModel
from rig.ident.delays import DelayModel, DelayStructure, Normalisation
from rig.ident.narx import NarxModel

FORMAT = "rig-model"
FORMAT_VERSION = 1
SUFFIX = ".npz"


def _arrays(model: DelayModel) -> dict[str, np.ndarray]:
    if isinstance(model, NarxModel):
        return {"W1": model.W1, "b1": model.b1, "w2": model.w2, "b2": np.array([model.b2])}
    if isinstance(model, HammersteinModel):
        return {
            "theta": model.theta,
            "c": np.array([model.c]),
            "knots": model.knots,
            "gains": model.gains,
        }
    if isinstance(model, ArxModel):
        return {"theta": model.theta, "c": np.array([model.c])}
    raise ModelFileError(f"cannot save a model of type {type(model).__name__}")


def _header(model: DelayModel) -> dict[str, Any]:
    return {
        "kind": model.kind,
        "structure": model.structure.to_dict(),
        "normalisation": model.norm.to_dict(),
        "dt": model.dt,
        "output_limits": None if model.output_limits is None else list(model.output_limits),
        "meta": model.meta,
    }


def _checksum(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        h.update(name.encode())
        h.update(np.ascontiguousarray(arrays[name], dtype=np.float64).tobytes())
    return h.hexdigest()


def save_model(model: DelayModel | CombinedModel, path: str | os.PathLike) -> Path:
    """Write ``model`` to ``path`` (``.npz``), atomically (temporary file, then rename)."""
    path = Path(path)
    if isinstance(model, CombinedModel):
        arrays, parts = {}, {}
        for name, part in (("mpc", model.mpc), ("apc", model.apc), ("coupled", model.coupled)):
            if part is None:
                continue
            arrays.update({f"{name}.{k}": v for k, v in _arrays(part).items()})
            parts[name] = _header(part)
        header = {"kind": "combined", "parts": parts, "meta": model.meta}
    else:
        arrays, header = dict(_arrays(model)), _header(model)
    arrays = {k: np.asarray(v, dtype=np.float64) for k, v in arrays.items()}
    header.update(
        format=FORMAT,
        format_version=FORMAT_VERSION,
        rig_version=__version__,
        arrays_sha256=_checksum(arrays),
    )
    blob = json.dumps(header, sort_keys=True, allow_nan=True).encode()
    buffer = io.BytesIO()
    np.savez(buffer, header=np.frombuffer(blob, dtype=np.uint8), **arrays)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(buffer.getvalue())
    os.replace(tmp, path)
    return path


def load_model(path: str | os.PathLike) -> DelayModel | CombinedModel:
    """Read a model file written by :func:`save_model`.

    Raises :class:`~rig.errors.ModelFileError` naming the file for anything that is
    missing, corrupt, of another format version, or inconsistent.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {name: npz[name] for name in npz.files}
    except FileNotFoundError:
        raise ModelFileError(f"{path}: model file not found") from None
    except IsADirectoryError:
        raise ModelFileError(f"{path}: is a directory, not a model file") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        raise ModelFileError(f"{path}: not a readable model file ({exc})") from None
    if "header" not in arrays:
        raise ModelFileError(f"{path}: no header: not a rig model file")
    try:
        header = json.loads(arrays.pop("header").astype(np.uint8).tobytes().decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelFileError(f"{path}: header is not valid JSON ({exc})") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise ModelFileError(f"{path}: not a rig model file (format tag missing)")
    if header.get("format_version") != FORMAT_VERSION:
        raise ModelFileError(
            f"{path}: model format version {header.get('format_version')!r}, this rig reads {FORMAT_VERSION}"
        )
    if header.get("arrays_sha256") != _checksum(arrays):
        raise ModelFileError(
            f"{path}: weights do not match the header checksum (file corrupt or edited)"
        )
    try:
        if header.get("kind") == "combined":
            parts = header["parts"]
            mpc, apc, coupled = (
                _build(
                    parts[name],
                    {k.split(".", 1)[1]: v for k, v in arrays.items() if k.startswith(name + ".")},
                )
                if name in parts
                else None
                for name in ("mpc", "apc", "coupled")
            )
            if mpc is None or apc is None:
                raise ModelFileError(
                    "combined model lacks its " + ("MPC" if mpc is None else "APC") + " part"
                )
            return CombinedModel(mpc, apc, meta=header.get("meta") or {}, coupled=coupled)
        return _build(header, arrays)
    except ModelFileError as exc:
        raise ModelFileError(f"{path}: {exc}") from None
    except (ConfigError, KeyError, TypeError, ValueError, IndexError) as exc:
        raise ModelFileError(
            f"{path}: inconsistent model file ({type(exc).__name__}: {exc})"
        ) from None


def _build(header: dict, arrays: dict[str, np.ndarray]) -> DelayModel:
    kind = header.get("kind")
    need = {
        "narx": ("W1", "b1", "w2", "b2"),
        "arx": ("theta", "c"),
        "hammerstein": ("theta", "c", "knots", "gains"),
    }
    if kind not in need:
        raise ModelFileError(f"unknown model kind {kind!r}")
    missing = [k for k in need[kind] if k not in arrays]
    if missing:
        raise ModelFileError(f"{kind} model lacks arrays {', '.join(missing)}")
    if not all(np.all(np.isfinite(arrays[k])) for k in need[kind]):
        raise ModelFileError(f"{kind} model has non-finite weights")
    structure = DelayStructure(**header["structure"])
    norm = Normalisation.from_dict(header["normalisation"])
    if norm.u_mean.shape != (structure.n_u,) or norm.u_std.shape != (structure.n_u,):
        raise ModelFileError(
            f"normalisation has {norm.u_mean.shape} inputs, delays say {structure.n_u}"
        )
    limits = header.get("output_limits")
    limits = None if limits is None else (float(limits[0]), float(limits[1]))
    common = {"output_limits": limits, "meta": header.get("meta") or {}}
    dt = float(header["dt"])
    a = arrays
    if kind == "narx":
        return NarxModel(
            structure, norm, dt, a["W1"], a["b1"], a["w2"], float(a["b2"][0]), **common
        )
    if kind == "arx":
        return ArxModel(structure, norm, dt, a["theta"], float(a["c"][0]), **common)
    return HammersteinModel(
        structure, norm, dt, a["theta"], float(a["c"][0]), a["knots"], a["gains"], **common
    )
