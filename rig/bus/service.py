"""``rig bus up | down | status``: SocketCAN vcan0 where possible, else the loopback hub."""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rig.bus import socketcan
from rig.bus.protocol import (
    CTRL_STATS,
    INTERFACE_NAME,
    RECORD,
    RECORD_SIZE,
    control_record,
    parse_address,
)
from rig.bus.state import (
    HUB_LOG_FILE,
    HUB_PID_FILE,
    HUB_READY_FILE,
    ensure_state_dir,
    forget_recorded_bus,
    read_recorded_bus,
    write_recorded_bus,
)
from rig.errors import BusError

log = logging.getLogger("rig.bus")

KINDS = ("auto", "socketcan", "hub")


@dataclass
class UpResult:
    record: dict[str, Any]
    already_up: bool
    notes: list[str]


def bus_up(kind: str = "auto", *, port: int = 0, vcan: str = socketcan.DEFAULT_VCAN) -> UpResult:
    """Bring up the rig's bus (idempotent) and record it as the default."""
    recorded = read_recorded_bus()
    if recorded is not None and recorded_bus_alive(recorded):
        wanted = {"socketcan": "socketcan", "hub": INTERFACE_NAME}.get(kind)
        if wanted is None or recorded["interface"] == wanted:
            return UpResult(recorded, True, [])
        raise BusError(f"{describe_record(recorded)} is already up; run `rig bus down` first")
    if recorded is not None:
        forget_recorded_bus()
    notes: list[str] = []
    if kind in ("auto", "socketcan"):
        if socketcan.socketcan_supported():
            try:
                created = socketcan.create_vcan(vcan)
            except socketcan.PrivilegeError as exc:
                if kind == "socketcan":
                    raise
                notes.append(f"SocketCAN is available but {exc}")
                notes.append("falling back to the loopback hub")
            else:
                record = {
                    "interface": "socketcan",
                    "channel": vcan,
                    "created": created,
                    "started": time.time(),
                }
                write_recorded_bus(record)
                return UpResult(record, False, notes)
        elif kind == "socketcan":
            raise BusError(
                "this kernel has no SocketCAN (AF_CAN sockets fail); use `rig bus up --kind hub`"
            )
        else:
            notes.append("no SocketCAN on this kernel: starting the loopback hub")
    return UpResult(start_hub(port=port), False, notes)


def start_hub(host: str = "127.0.0.1", port: int = 0, timeout: float = 10.0) -> dict[str, Any]:
    """Start the hub as a background service and record it."""
    directory = ensure_state_dir()
    ready = directory / HUB_READY_FILE
    ready.unlink(missing_ok=True)
    log_path = directory / HUB_LOG_FILE
    with log_path.open("ab") as log_file:
        launcher = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "rig.bus.hub",
                "--daemon",
                "--host",
                host,
                "--port",
                str(port),
                "--ready-file",
                str(ready),
            ],
            stdin=subprocess.DEVNULL,
            stdout=log_file,
            stderr=log_file,
            start_new_session=True,
            close_fds=True,
        )
    launcher.wait(timeout)  # the hub forks into the background and the launcher exits at once
    deadline = time.monotonic() + timeout
    while not ready.exists():
        if time.monotonic() > deadline:
            raise BusError(f"the loopback hub did not start within {timeout:.0f} s; see {log_path}")
        time.sleep(0.02)
    info = json.loads(ready.read_text())
    if "error" in info:
        raise BusError(f"the loopback hub failed to start: {info['error']}; see {log_path}")
    (directory / HUB_PID_FILE).write_text(f"{info['pid']}\n")
    record = {
        "interface": INTERFACE_NAME,
        "channel": f"{info['host']}:{info['port']}",
        "pid": info["pid"],
        "log": str(log_path),
        "started": time.time(),
    }
    write_recorded_bus(record)
    return record


def bus_down() -> str | None:
    """Stop what ``rig bus up`` started; returns its description or None if nothing was up."""
    recorded = read_recorded_bus()
    if recorded is None:
        return None
    description = describe_record(recorded)
    if recorded["interface"] == INTERFACE_NAME:
        pid = recorded.get("pid")
        if isinstance(pid, int) and pid > 1 and _is_hub_process(pid):
            _terminate(pid)
    elif recorded["interface"] == "socketcan" and recorded.get("created"):
        socketcan.delete_vcan(str(recorded["channel"]))
    forget_recorded_bus()
    return description


def describe_record(record: dict[str, Any]) -> str:
    if record["interface"] == INTERFACE_NAME:
        return f"loopback hub {record['channel']} (pid {record.get('pid', '?')})"
    return f"{record['interface']} {record['channel']}"


def recorded_bus_alive(record: dict[str, Any]) -> bool:
    if record["interface"] == INTERFACE_NAME:
        try:
            hub_stats(str(record["channel"]), timeout=1.0)
        except BusError:
            return False
        return True
    if record["interface"] == "socketcan":
        return socketcan.interface_exists(str(record["channel"]))
    return True


def hub_stats(channel: str, timeout: float = 2.0) -> dict[str, Any]:
    """Ask a running hub for its statistics (clients, frames relayed ...)."""
    host, port = parse_address(channel)
    try:
        with socket.create_connection((host, port), timeout=timeout) as sock:
            sock.sendall(control_record(CTRL_STATS))
            header = _read_exactly(sock, RECORD_SIZE)
            length = int.from_bytes(RECORD.unpack(header)[4], "little")
            stats = json.loads(_read_exactly(sock, length))
    except (OSError, ValueError) as exc:
        raise BusError(f"no loopback hub answers at {channel}: {exc}") from None
    return stats


def _read_exactly(sock: socket.socket, size: int) -> bytes:
    data = bytearray()
    while len(data) < size:
        chunk = sock.recv(size - len(data))
        if not chunk:
            raise ConnectionError("connection closed")
        data += chunk
    return bytes(data)


def _pid_alive(pid: int) -> bool:
    if pid <= 1:  # 0 and -1 would address process groups
        return False
    try:
        if os.waitpid(pid, os.WNOHANG) != (0, 0):
            return False  # our own child, now reaped
    except ChildProcessError:
        pass
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _is_hub_process(pid: int) -> bool:
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return _pid_alive(pid)
    return b"rig.bus.hub" in cmdline and _pid_alive(pid)


def _terminate(pid: int, timeout: float = 5.0) -> None:
    if pid <= 1:
        raise ValueError(f"refusing to signal pid {pid}")
    try:
        os.kill(pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    deadline = time.monotonic() + timeout
    while _pid_alive(pid):
        if time.monotonic() > deadline:
            os.kill(pid, signal.SIGKILL)
            deadline = time.monotonic() + timeout
        time.sleep(0.02)
