"""Sidecar metadata ``<log>.json`` next to every log ``rig log`` writes."""

from __future__ import annotations

import contextlib
import json
import os
import secrets
from pathlib import Path
from typing import Any

from rig.errors import LogFormatError


def sidecar_path(log_path: str | Path) -> Path:
    log_path = Path(log_path)
    return log_path.with_name(log_path.name + ".json")


def write_sidecar(log_path: str | Path, meta: dict[str, Any], *, exclusive: bool = False) -> Path:
    """Write ``meta`` (JSON-serialisable) atomically to ``<log>.json``.

    The JSON goes to a temporary of a unique name first, deleted if writing it fails (a
    full disk leaves nothing behind), then is renamed over the sidecar; with ``exclusive``
    it is linked to the sidecar's name instead, so an existing sidecar (one written meanwhile
    by another recording) is never replaced: :class:`FileExistsError`. Raises
    :class:`OSError` when the sidecar cannot be written.
    """
    path = sidecar_path(log_path)
    text = json.dumps(meta, indent=2, sort_keys=True, default=str) + "\n"
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    descriptor = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(descriptor, "w") as file:
            file.write(text)
        if exclusive:
            os.link(tmp, path)
        else:
            os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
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
