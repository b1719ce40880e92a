"""Where ``rig bus up`` records the bus it brought up (and the hub's pid and log).

The state directory is ``$RIG_STATE_DIR`` if set, else ``$XDG_RUNTIME_DIR/rig``,
else ``/tmp/rig-$UID``. It holds ``bus.json`` (the recorded bus: python-can
``interface`` and ``channel`` plus what started it, and the hub's token),
``hub.pid``, ``hub.log`` and ``bus.lock`` (held by ``rig bus up`` and ``rig bus down``).

The directory is trusted only if it is a real directory (not a symlink) owned by
this user with no group or world access (mode 0700; it is created so). Any other
state makes every function here raise :class:`~rig.errors.BusError` naming the
directory and what is wrong, so another local user cannot plant a ``bus.json``
pointing at their hub or a symlink that makes us overwrite a file. Files inside
are opened relative to the checked directory's descriptor with ``O_NOFOLLOW``,
written with mode 0600, and replaced atomically through an ``O_EXCL`` temporary.
"""

from __future__ import annotations

import fcntl
import json
import os
import stat
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import IO, Any

from rig.errors import BusError

BUS_FILE = "bus.json"
HUB_PID_FILE = "hub.pid"
HUB_LOG_FILE = "hub.log"
LOCK_FILE = "bus.lock"
#: Written by hubs of earlier versions; removed with the bus record.
HUB_READY_FILE = "hub.ready"

_NOFOLLOW = os.O_NOFOLLOW | os.O_CLOEXEC


def state_dir() -> Path:
    """The directory holding the rig's runtime state (neither created nor checked here)."""
    explicit = os.environ.get("RIG_STATE_DIR")
    if explicit:
        return Path(explicit)
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    if runtime and os.path.isdir(runtime):
        return Path(runtime) / "rig"
    return Path(tempfile.gettempdir()) / f"rig-{os.getuid()}"


def _refuse(directory: Path, problem: str) -> BusError:
    return BusError(
        f"state directory {directory} {problem}: refusing to use it "
        "(remove it, or set RIG_STATE_DIR to a directory of your own with mode 0700)"
    )


def _check(directory: Path, info: os.stat_result) -> None:
    if stat.S_ISLNK(info.st_mode):
        raise _refuse(directory, "is a symlink")
    if not stat.S_ISDIR(info.st_mode):
        raise _refuse(directory, "is not a directory")
    if info.st_uid != os.geteuid():
        raise _refuse(directory, f"is owned by uid {info.st_uid}, not by us (uid {os.geteuid()})")
    if info.st_mode & 0o077:
        raise _refuse(
            directory, f"has mode {stat.S_IMODE(info.st_mode):04o} (group or world access)"
        )


@contextmanager
def _open_dir(create: bool) -> Iterator[int | None]:
    """A descriptor of the checked state directory, or ``None`` if it is missing and not created."""
    directory = state_dir()
    if create:
        directory.parent.mkdir(parents=True, exist_ok=True)
        with suppress(FileExistsError):
            directory.mkdir(mode=0o700)
    try:
        _check(directory, os.lstat(directory))
        fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY | _NOFOLLOW)
    except FileNotFoundError:
        yield None
        return
    except OSError as exc:
        raise BusError(f"state directory {directory}: {exc.strerror}") from None
    try:
        _check(directory, os.fstat(fd))  # the directory opened is the one checked
        yield fd
    finally:
        os.close(fd)


def ensure_state_dir() -> Path:
    """The state directory, created (mode 0700) if missing; raises if it is not safe."""
    with _open_dir(create=True):
        return state_dir()


def read_state_file(name: str) -> str | None:
    """The text of state file ``name``, or ``None`` if it (or the directory) does not exist."""
    with _open_dir(create=False) as dir_fd:
        if dir_fd is None:
            return None
        try:
            fd = os.open(name, os.O_RDONLY | _NOFOLLOW, dir_fd=dir_fd)
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise BusError(f"{state_dir() / name}: {exc.strerror}") from None
        with open(fd, encoding="utf-8", errors="replace") as file:
            return file.read()


def write_state_file(name: str, text: str) -> Path:
    """Replace state file ``name`` with ``text`` (mode 0600), atomically."""
    with _open_dir(create=True) as dir_fd:
        assert dir_fd is not None
        tmp = name + ".tmp"
        with suppress(FileNotFoundError):  # a stale temporary (a symlink is removed, not followed)
            os.unlink(tmp, dir_fd=dir_fd)
        try:
            fd = os.open(
                tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | _NOFOLLOW, 0o600, dir_fd=dir_fd
            )
            with open(fd, "w", encoding="utf-8") as file:
                file.write(text)
            os.replace(tmp, name, src_dir_fd=dir_fd, dst_dir_fd=dir_fd)
        except OSError as exc:
            raise BusError(f"cannot write {state_dir() / name}: {exc.strerror}") from None
    return state_dir() / name


def write_atomically(path: Path, text: str) -> None:
    """Replace ``path`` with ``text`` (mode 0600) through an ``O_EXCL`` temporary, following no
    symlink; for files in a directory the caller has checked (the hub's ready file)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.unlink(missing_ok=True)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | _NOFOLLOW, 0o600)
    with open(fd, "w", encoding="utf-8") as file:
        file.write(text)
    os.replace(tmp, path)


@contextmanager
def state_lock() -> Iterator[None]:
    """Hold the state directory's lock (``flock`` on its lock file, opened without following a
    symlink), waiting for whoever holds it: bringing a bus up or down is one at a time."""
    with _open_dir(create=True) as dir_fd:
        assert dir_fd is not None
        try:
            fd = os.open(LOCK_FILE, os.O_RDWR | os.O_CREAT | _NOFOLLOW, 0o600, dir_fd=dir_fd)
        except OSError as exc:
            raise BusError(f"cannot open {state_dir() / LOCK_FILE}: {exc.strerror}") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def open_state_log(name: str) -> IO[bytes]:
    """State file ``name`` opened for appending (created 0600), never through a symlink."""
    with _open_dir(create=True) as dir_fd:
        assert dir_fd is not None
        try:
            fd = os.open(
                name, os.O_WRONLY | os.O_APPEND | os.O_CREAT | _NOFOLLOW, 0o600, dir_fd=dir_fd
            )
        except OSError as exc:
            raise BusError(f"cannot open {state_dir() / name}: {exc.strerror}") from None
        return open(fd, "ab")


def remove_state_files(*names: str) -> None:
    """Delete state files (a symlink is removed, never followed); missing ones are fine."""
    with _open_dir(create=False) as dir_fd:
        if dir_fd is None:
            return
        for name in names:
            with suppress(FileNotFoundError):
                os.unlink(name, dir_fd=dir_fd)


def read_recorded_bus() -> dict[str, Any] | None:
    """The bus recorded by ``rig bus up``, or ``None``."""
    path = state_dir() / BUS_FILE
    text = read_state_file(BUS_FILE)
    if text is None:
        return None
    try:
        record = json.loads(text)
    except ValueError as exc:
        raise BusError(
            f"{path}: unreadable bus record ({exc}); run `rig bus down` then `rig bus up`"
        ) from None
    if not isinstance(record, dict) or "interface" not in record or "channel" not in record:
        raise BusError(
            f"{path}: bus record lacks interface/channel; run `rig bus down` then `rig bus up`"
        )
    return record


def write_recorded_bus(record: dict[str, Any]) -> Path:
    return write_state_file(BUS_FILE, json.dumps(record, indent=2) + "\n")


def forget_recorded_bus() -> None:
    remove_state_files(BUS_FILE, HUB_PID_FILE, HUB_READY_FILE)
