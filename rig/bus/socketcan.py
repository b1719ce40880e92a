"""SocketCAN detection and ``vcan`` bring-up (Linux)."""

from __future__ import annotations

import shutil
import socket
import subprocess
from pathlib import Path

from rig.errors import BusError

DEFAULT_VCAN = "vcan0"


class PrivilegeError(BusError):
    """Creating a vcan interface needs root (or CAP_NET_ADMIN)."""


def socketcan_supported() -> bool:
    """True if this kernel offers SocketCAN raw sockets (AF_CAN)."""
    if not hasattr(socket, "AF_CAN"):
        return False
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError:
        return False
    return True


def interface_exists(name: str = DEFAULT_VCAN) -> bool:
    return Path("/sys/class/net", name).exists()


def interface_is_up(name: str = DEFAULT_VCAN) -> bool:
    try:
        flags = int(Path("/sys/class/net", name, "flags").read_text(), 16)
    except (OSError, ValueError):
        return False
    return bool(flags & 0x1)  # IFF_UP


def _run(command: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(command, capture_output=True, text=True, check=False)


def manual_commands(name: str = DEFAULT_VCAN) -> str:
    return (
        f"sudo modprobe vcan && sudo ip link add dev {name} type vcan && sudo ip link set up {name}"
    )


def create_vcan(name: str = DEFAULT_VCAN) -> bool:
    """Create (if missing) and raise the vcan interface ``name``.

    Returns True if this call created it. Raises :class:`PrivilegeError` when
    the kernel refuses for lack of privilege and :class:`BusError` otherwise.
    """
    if shutil.which("ip") is None:
        raise BusError(f"`ip` (iproute2) is not installed; cannot create {name}")
    created = False
    if not interface_exists(name):
        if shutil.which("modprobe") is not None:
            _run(["modprobe", "vcan"])  # may already be loaded or built in
        result = _run(["ip", "link", "add", "dev", name, "type", "vcan"])
        if result.returncode != 0:
            _raise_for(result, name, "ip link add")
        created = True
    if not interface_is_up(name):
        result = _run(["ip", "link", "set", "up", name])
        if result.returncode != 0:
            _raise_for(result, name, "ip link set up")
    return created


def delete_vcan(name: str = DEFAULT_VCAN) -> None:
    result = _run(["ip", "link", "delete", name])
    if result.returncode != 0 and interface_exists(name):
        _raise_for(result, name, "ip link delete")


def _raise_for(result: subprocess.CompletedProcess[str], name: str, step: str) -> None:
    reason = (result.stderr or result.stdout).strip() or f"exit {result.returncode}"
    if "not permitted" in reason.lower() or "permission denied" in reason.lower():
        raise PrivilegeError(
            f"{step} {name} needs root or CAP_NET_ADMIN ({reason}); run: {manual_commands(name)}"
        )
    raise BusError(f"{step} {name} failed: {reason}")
