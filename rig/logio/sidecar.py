"""Sidecar metadata ``<log>.json`` next to every log ``rig log`` writes."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from rig.errors import LogFormatError


def sidecar_path(log_path: str | Path) -> Path:
    log_path = Path(log_path)
    return log_path.with_name(log_path.name + ".json")


def write_sidecar(log_path: str | Path, meta: dict[str, Any]) -> Path:
    """Write ``meta`` (JSON-serialisable) atomically to ``<log>.json``."""
    path = sidecar_path(log_path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(meta, indent=2, sort_keys=True, default=str) + "\n")
    tmp.replace(path)
    return path


def read_sidecar(log_path: str | Path) -> dict[str, Any]:
    """The sidecar of ``log_path``; ``{}`` if the log has none (e.g. a plain candump log)."""
    path = sidecar_path(log_path)
    try:
        meta = json.loads(path.read_text())
    except FileNotFoundError:
        return {}
    except (OSError, ValueError) as exc:
        raise LogFormatError(f"{path}: unreadable sidecar: {exc}") from None
    if not isinstance(meta, dict):
        raise LogFormatError(f"{path}: sidecar is not a JSON object")
    return meta
