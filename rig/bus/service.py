"""``rig bus up | down | status | serve``: SocketCAN vcan0 where possible, else the loopback hub."""

from __future__ import annotations

import asyncio
import json
import logging
import os
import secrets
import select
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
    ensure_state_dir,
    forget_recorded_bus,
    open_state_log,
    read_recorded_bus,
    state_lock,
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
    """Bring up the rig's bus (idempotent) and record it as the default.

    Runs under the state directory's lock, so two at once bring up one bus: the second
    finds the first one's record, and its hub proven to be the one recorded.
    """
    with state_lock():
        return _bus_up(kind, port, vcan)


def _bus_up(kind: str, port: int, vcan: str) -> UpResult:
    recorded = read_recorded_bus()
    if recorded is not None and recorded_bus_alive(recorded):
        wanted = {"socketcan": "socketcan", "hub": INTERFACE_NAME}.get(kind)
        if wanted is None or recorded["interface"] == wanted:
            return UpResult(recorded, True, [])
        raise BusError(f"{describe_record(recorded)} is already up; run `rig bus down` first")
    notes: list[str] = []
    if recorded is not None:
        if recorded["interface"] == INTERFACE_NAME:
            _stop_hub(recorded)  # a hub of ours that stopped answering must not run on, unrecorded
        forget_recorded_bus()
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
    """Start the hub as a background service requiring a token, and record it (with the token).

    The hub reports ``{host, port, pid, token}`` through an inherited pipe, never through
    a file a swapped state directory could redirect. If anything fails after the hub was
    started (it reports an error or nothing in ``timeout``, the state directory turns
    unsafe), the hub is stopped before the :class:`BusError` is raised: no hub runs
    unrecorded.
    """
    directory = ensure_state_dir()
    log_path = directory / HUB_LOG_FILE
    read_end, write_end = os.pipe()
    try:
        with open_state_log(HUB_LOG_FILE) as log_file:
            process = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "rig",
                    "bus",
                    "serve",
                    "--auth",
                    "--host",
                    host,
                    "--port",
                    str(port),
                    "--ready-fd",
                    str(write_end),
                ],
                stdin=subprocess.DEVNULL,
                stdout=log_file,
                stderr=log_file,
                start_new_session=True,  # the hub outlives `rig bus up` and its terminal
                pass_fds=(write_end,),
            )
    except BaseException:
        os.close(read_end)
        raise
    finally:
        os.close(write_end)
    try:
        with open(read_end, "rb", buffering=0) as pipe:
            info = _read_ready(pipe, timeout, log_path)
        if "error" in info:
            raise BusError(f"the loopback hub failed to start: {info['error']}; see {log_path}")
        if info.get("pid") != process.pid:
            raise BusError(f"the loopback hub reported pid {info.get('pid')}, not {process.pid}")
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
    except BaseException:
        process.kill()
        process.wait()
        raise
    return record


def _read_ready(pipe: Any, timeout: float, log_path: Path) -> dict[str, Any]:
    """The hub's JSON report from the ready pipe: one line, within ``timeout`` in all."""
    deadline = time.monotonic() + timeout
    data = b""
    while not data.endswith(b"\n") and len(data) < MAX_STATS_BYTES:
        remaining = deadline - time.monotonic()
        if remaining <= 0 or not select.select([pipe], [], [], remaining)[0]:
            raise BusError(f"the loopback hub did not start within {timeout:.0f} s; see {log_path}")
        chunk = pipe.read(4096)
        if not chunk:
            raise BusError(f"the loopback hub exited before it was ready; see {log_path}")
        data += chunk
    try:
        info = json.loads(data)
    except ValueError:
        info = None
    if not isinstance(info, dict):
        raise BusError(f"the loopback hub's ready report is not a JSON object; see {log_path}")
    return info


def run_hub(
    host: str = "127.0.0.1",
    port: int = 0,
    *,
    ready_file: Path | None = None,
    ready_fd: int | None = None,
    auth: bool = False,
    **options: Any,
) -> int:
    """``rig bus serve``: run the hub until SIGTERM/SIGINT; 0 when stopped, 2 for a
    non-loopback host, 3 if it cannot listen.

    ``options`` are :class:`rig.bus.hub.Hub`'s; ``auth`` makes up its token. Once listening
    (or failing) the hub reports ``{host, port, pid[, token]}`` (or ``{error}``) as one JSON
    line to the inherited descriptor ``ready_fd`` (how ``rig bus up`` starts it) and/or to
    ``ready_file`` (mode 0600, for a directory only the caller can write).
    """
    from rig.bus import hub

    logging.basicConfig(
        level=logging.INFO,
        stream=sys.stderr,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        force=True,
    )

    def report(info: dict[str, object]) -> None:
        line = json.dumps(info) + "\n"
        if ready_file is not None:
            write_atomically(ready_file, line)
        if ready_fd is not None:
            try:
                os.write(ready_fd, line.encode())
                os.close(ready_fd)
            except OSError as exc:  # whoever started us is gone: nobody will record this hub
                raise SystemExit(
                    f"cannot report readiness on descriptor {ready_fd}: {exc}"
                ) from None

    token = secrets.token_bytes(TOKEN_SIZE) if auth else None
    if not is_loopback(host):
        error, code = f"the hub binds loopback only, not {host!r}", 2
    else:
        try:
            asyncio.run(hub.serve(host, port, ready=report, token=token, **options))
            return 0
        except OSError as exc:
            error, code = f"cannot listen on {host}:{port}: {exc}", 3
    log.error("%s", error)
    report({"error": error})
    return code


def bus_down() -> str | None:
    """Stop what ``rig bus up`` started (under the state directory's lock); returns its
    description or None if nothing was up."""
    with state_lock():
        recorded = read_recorded_bus()
        if recorded is None:
            return None
        description = describe_record(recorded)
        if recorded["interface"] == INTERFACE_NAME:
            if not _stop_hub(recorded):
                log.warning("%s was not running; its record is removed", description)
        elif recorded["interface"] == "socketcan" and recorded.get("created"):
            socketcan.delete_vcan(str(recorded["channel"]))
        forget_recorded_bus()
    return description


def _stop_hub(record: dict[str, Any]) -> bool:
    """Stop the recorded hub if it still runs as our hub process; whether it did."""
    pid = record.get("pid")
    if isinstance(pid, int) and _is_hub_process(pid):
        _terminate(pid)
        return True
    return False


def describe_record(record: dict[str, Any]) -> str:
    if record["interface"] == INTERFACE_NAME:
        return f"loopback hub {record['channel']} (pid {record.get('pid', '?')})"
    return f"{record['interface']} {record['channel']}"


def recorded_bus_alive(record: dict[str, Any]) -> bool:
    if record["interface"] == INTERFACE_NAME:
        try:
            recorded_hub_stats(record, timeout=1.0)
        except BusError:
            return False
        return True
    if record["interface"] == "socketcan":
        return socketcan.interface_exists(str(record["channel"]))
    return True


def recorded_hub_stats(record: dict[str, Any], timeout: float = 2.0) -> dict[str, Any]:
    """The statistics of the hub ``rig bus up`` recorded, once what answers is proven to be it.

    The recorded pid must be a live hub process of this user, holding the socket that
    listens on the recorded port, and the statistics must come from that pid. After the
    hub dies, anything else listening on its port (another user's process) is a
    :class:`BusError`, never taken for it. (Clients check more: the hub must prove it holds
    the token before they join, see :class:`~rig.bus.hub_client.HubBus`.)
    """
    channel = str(record["channel"])
    pid = record.get("pid")
    if not isinstance(pid, int) or not _is_hub_process(pid):
        raise BusError(f"the recorded hub (pid {pid}) is not running")
    try:
        _, port = parse_address(channel)
    except ValueError as exc:
        raise BusError(f"bus record: {exc}") from None
    if not _listens_on(pid, port):
        raise BusError(f"the recorded hub (pid {pid}) does not listen on {channel}")
    stats = hub_stats(channel, timeout)
    if stats.get("pid") != pid:
        raise BusError(f"what answers at {channel} is not the recorded hub (pid {pid})")
    return stats


def hub_stats(channel: str, timeout: float = 2.0) -> dict[str, Any]:
    """Ask a running hub for its statistics (clients, frames relayed ...), within ``timeout``
    seconds in all.

    Whatever answers is read with bounds: a reply that is not a statistics record, or
    announces more than :data:`MAX_STATS_BYTES`, is a :class:`BusError` (not a rig hub), as
    is a bad channel or a reply not complete in time.
    """
    deadline = time.monotonic() + timeout
    try:
        host, port = parse_address(channel)
        with socket.create_connection((host, port), timeout=timeout) as sock:
            sock.sendall(control_record(CTRL_STATS))
            head = _read_exactly(sock, RECORD_SIZE, deadline)
            _, command, flags, _, payload = RECORD.unpack(head)
            length = int.from_bytes(payload, "little")
            if command != CTRL_STATS or not flags & FLAG_CONTROL:
                raise BusError(f"what answers at {channel} is not a rig hub (no statistics record)")
            if length > MAX_STATS_BYTES:
                raise BusError(
                    f"what answers at {channel} is not a rig hub: it announces {length} bytes "
                    f"of statistics (at most {MAX_STATS_BYTES})"
                )
            stats = json.loads(_read_exactly(sock, length, deadline))
    except (OSError, ValueError) as exc:
        raise BusError(f"no loopback hub answers at {channel}: {exc}") from None
    if not isinstance(stats, dict):
        raise BusError(f"what answers at {channel} is not a rig hub (statistics not an object)")
    return stats


def _read_exactly(sock: socket.socket, size: int, deadline: float) -> bytes:
    data = bytearray()
    while len(data) < size:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise TimeoutError(f"{len(data)} of {size} bytes by the deadline")
        sock.settimeout(remaining)
        chunk = sock.recv(min(size - len(data), 65536))
        if not chunk:
            raise ConnectionError("connection closed")
        data += chunk
    return bytes(data)


def _listening_inodes(port: int) -> set[str]:
    """Inodes of the TCP sockets listening on ``port`` (any address), from /proc/net."""
    inodes = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            if (
                len(fields) > 9
                and fields[3] == "0A"
                and int(fields[1].rsplit(":", 1)[1], 16) == port
            ):
                inodes.add(fields[9])
    return inodes


def _listens_on(pid: int, port: int) -> bool:
    """Whether process ``pid`` holds a socket listening on TCP ``port``."""
    sockets = {f"socket:[{inode}]" for inode in _listening_inodes(port)}
    try:
        descriptors = os.listdir(f"/proc/{pid}/fd")
    except OSError:
        return False
    for descriptor in descriptors:
        try:
            if os.readlink(f"/proc/{pid}/fd/{descriptor}") in sockets:
                return True
        except OSError:
            continue
    return False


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
    """Whether ``pid`` is a live hub process (``rig bus serve``) of this user."""
    if pid <= 1:
        return False
    try:
        owner = os.stat(f"/proc/{pid}").st_uid
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False
    started_by_rig = b"rig\0bus\0serve" in cmdline
    return owner == os.geteuid() and started_by_rig and _pid_alive(pid)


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
