"""``rig bus up | down | status | serve``: SocketCAN vcan0 where possible, else the loopback hub."""

from __future__ import annotations

import asyncio
import json
import logging
import os
import secrets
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
    FLAG_CONTROL,
    INTERFACE_NAME,
    RECORD,
    RECORD_SIZE,
    TOKEN_SIZE,
    control_record,
    is_loopback,
    parse_address,
)
from rig.bus.state import (
    HUB_LOG_FILE,
    HUB_PID_FILE,
    HUB_READY_FILE,
    ensure_state_dir,
    forget_recorded_bus,
    open_state_log,
    read_recorded_bus,
    read_state_file,
    remove_state_files,
    write_atomically,
    write_recorded_bus,
    write_state_file,
)
from rig.errors import BusError

log = logging.getLogger("rig.bus")

#: Longest statistics document accepted from a hub (a real one sends well under 1 kB).
MAX_STATS_BYTES = 64 * 1024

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
    """Start the hub as a background service requiring a token, and record it (with the token)."""
    directory = ensure_state_dir()
    ready = directory / HUB_READY_FILE
    remove_state_files(HUB_READY_FILE)
    log_path = directory / HUB_LOG_FILE
    with open_state_log(HUB_LOG_FILE) as log_file:
        launcher = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "rig",
                "bus",
                "serve",
                "--daemon",
                "--auth",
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
    while (text := read_state_file(HUB_READY_FILE)) is None:
        if time.monotonic() > deadline:
            raise BusError(f"the loopback hub did not start within {timeout:.0f} s; see {log_path}")
        time.sleep(0.02)
    info = json.loads(text)
    if "error" in info:
        raise BusError(f"the loopback hub failed to start: {info['error']}; see {log_path}")
    write_state_file(HUB_PID_FILE, f"{info['pid']}\n")
    record = {
        "interface": INTERFACE_NAME,
        "channel": f"{info['host']}:{info['port']}",
        "pid": info["pid"],
        "log": str(log_path),
        "started": time.time(),
        "token": info["token"],
    }
    write_recorded_bus(record)
    return record


def run_hub(
    host: str = "127.0.0.1",
    port: int = 0,
    *,
    ready_file: Path | None = None,
    daemon: bool = False,
    auth: bool = False,
    **options: Any,
) -> int:
    """``rig bus serve``: run the hub (forked into the background with ``daemon``) until
    SIGTERM/SIGINT; 0 when stopped, 2 for a non-loopback host, 3 if it cannot listen.

    ``options`` are :class:`rig.bus.hub.Hub`'s; ``auth`` makes up its token.
    """
    from rig.bus import hub

    logging.basicConfig(
        level=logging.INFO,
        stream=sys.stderr,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        force=True,
    )
    if daemon and os.fork() > 0:
        os._exit(0)
    token = secrets.token_bytes(TOKEN_SIZE) if auth else None
    if not is_loopback(host):
        error, code = f"the hub binds loopback only, not {host!r}", 2
    else:
        try:
            asyncio.run(hub.serve(host, port, ready_file=ready_file, token=token, **options))
            return 0
        except OSError as exc:
            error, code = f"cannot listen on {host}:{port}: {exc}", 3
    log.error("%s", error)
    if ready_file is not None:
        write_atomically(ready_file, json.dumps({"error": error}))
    return code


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
    """Ask a running hub for its statistics (clients, frames relayed ...).

    Whatever answers is read with bounds: a reply that is not a statistics record, or
    announces more than :data:`MAX_STATS_BYTES`, is a :class:`BusError` (not a rig hub).
    """
    host, port = parse_address(channel)
    try:
        with socket.create_connection((host, port), timeout=timeout) as sock:
            sock.sendall(control_record(CTRL_STATS))
            _, command, flags, _, payload = RECORD.unpack(_read_exactly(sock, RECORD_SIZE))
            length = int.from_bytes(payload, "little")
            if command != CTRL_STATS or not flags & FLAG_CONTROL:
                raise BusError(f"what answers at {channel} is not a rig hub (no statistics record)")
            if length > MAX_STATS_BYTES:
                raise BusError(
                    f"what answers at {channel} is not a rig hub: it announces {length} bytes "
                    f"of statistics (at most {MAX_STATS_BYTES})"
                )
            stats = json.loads(_read_exactly(sock, length))
    except (OSError, ValueError) as exc:
        raise BusError(f"no loopback hub answers at {channel}: {exc}") from None
    if not isinstance(stats, dict):
        raise BusError(f"what answers at {channel} is not a rig hub (statistics not an object)")
    return stats


def _read_exactly(sock: socket.socket, size: int) -> bytes:
    data = bytearray()
    while len(data) < size:
        chunk = sock.recv(min(size - len(data), 65536))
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
    started_by_rig = b"rig\0bus\0serve" in cmdline or b"rig.bus.hub" in cmdline
    return started_by_rig and _pid_alive(pid)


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
