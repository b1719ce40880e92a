"""A private bus for a campaign or demo that has to start one.

A campaign (or the demo) run with no bus configured brings up a bus of its own:
``rig bus up`` under a private state directory (a fresh temporary directory,
mode 0700), so the bus is recorded nowhere another rig process looks, and a
loopback hub on a free port of 127.0.0.1 (or, where SocketCAN works and may be
created, a vcan interface named after this process). Its children get the bus as
explicit python-can flags and inherit the private state directory, where the
hub's token is. On the way out only that bus is taken down: a second
campaign started meanwhile has its own, and a bus the user brought up is used
as it is and never touched.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

from rig.bus import resolve_bus_config
from rig.bus.service import UpResult, bus_down, bus_up, describe_record
from rig.errors import BusError

#: The variable naming the rig's state directory (see :mod:`rig.bus.state`).
STATE_DIR_ENV = "RIG_STATE_DIR"


def private_vcan_name(pid: int | None = None) -> str:
    """A vcan interface name of this process's own (at most 15 characters, as Linux allows)."""
    return f"vcanrig{os.getpid() if pid is None else pid}"[:15]


def bus_args_of(up: UpResult) -> list[str]:
    """The python-can flags that open the bus ``up`` brought up."""
    return ["-i", str(up.record["interface"]), "-c", str(up.record["channel"])]


@contextlib.contextmanager
def _state_dir(directory: Path) -> Iterator[None]:
    previous = os.environ.get(STATE_DIR_ENV)
    os.environ[STATE_DIR_ENV] = str(directory)
    try:
        yield
    finally:
        if previous is None:
            del os.environ[STATE_DIR_ENV]
        else:
            os.environ[STATE_DIR_ENV] = previous


@contextlib.contextmanager
def private_bus(say: Callable[[str], None]) -> Iterator[UpResult]:
    """Bring up a bus of this process's own, yield it, and take it (only it) down again.

    While it is up, ``RIG_STATE_DIR`` names the private directory, so this process
    and the children it starts meanwhile find the bus's record there (with the
    hub's token, which is never put on a command line). ``say`` gets one line each
    for what was brought up and taken down. If the bus cannot be brought up, the
    private directory stays (its hub log tells why).
    """
    directory = Path(tempfile.mkdtemp(prefix="rig-bus-"))
    with _state_dir(directory):
        up = bus_up(vcan=private_vcan_name())
        for note in up.notes:
            say(note)
        say(f"brought up {describe_record(up.record)}")
        try:
            yield up
        finally:
            say(f"took down {bus_down()}")
            shutil.rmtree(directory, ignore_errors=True)


@contextlib.contextmanager
def private_bus_if_needed(
    bus_args: Sequence[str], say: Callable[[str], None]
) -> Iterator[UpResult | None]:
    """A private bus if neither ``bus_args`` nor any configuration names one; else ``None``.

    Configured means what :func:`rig.bus.resolve_bus_config` finds: python-can's
    environment or configuration file, the bus ``rig bus up`` recorded, ``vcan0``.
    """
    needed = False
    if not bus_args:
        try:
            resolve_bus_config()
        except BusError:
            needed = True
    if not needed:
        yield None
        return
    with private_bus(say) as up:
        yield up
