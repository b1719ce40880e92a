"""Where ``rig bus up`` records the bus it brought up (and the hub's pid and log).

The state directory is ``$RIG_STATE_DIR`` if set, else ``$XDG_RUNTIME_DIR/rig``,
else ``/tmp/rig-$UID``. It holds ``bus.json`` (the recorded bus: python-can
``interface`` and ``channel`` plus what started it), ``hub.pid`` and ``hub.log``.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

from rig.errors import BusError

BUS_FILE = "bus.json"
HUB_PID_FILE = "hub.pid"
HUB_LOG_FILE = "hub.log"
HUB_READY_FILE = "hub.ready"


def state_dir() -> Path:
    """The directory holding the rig's runtime state (not created here)."""
    explicit = os.environ.get("RIG_STATE_DIR")
    if explicit:
        return Path(explicit)
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    if runtime and os.path.isdir(runtime):
        return Path(runtime) / "rig"
    return Path(tempfile.gettempdir()) / f"rig-{os.getuid()}"


def ensure_state_dir() -> Path:
    directory = state_dir()
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    return directory


def read_recorded_bus() -> dict[str, Any] | None:
    """The bus recorded by ``rig bus up``, or ``None``."""
    path = state_dir() / BUS_FILE
    try:
        record = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        raise BusError(
            f"{path}: unreadable bus record ({exc}); run `rig bus down` then `rig bus up`"
        ) from None
    if not isinstance(record, dict) or "interface" not in record or "channel" not in record:
        raise BusError(
            f"{path}: bus record lacks interface/channel; run `rig bus down` then `rig bus up`"
        )
    return record


def write_recorded_bus(record: dict[str, Any]) -> Path:
    path = ensure_state_dir() / BUS_FILE
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(record, indent=2) + "\n")
    tmp.replace(path)
    return path


def forget_recorded_bus() -> None:
    for name in (BUS_FILE, HUB_PID_FILE, HUB_READY_FILE):
        (state_dir() / name).unlink(missing_ok=True)
