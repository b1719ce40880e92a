"""Another local user against the rig's bus: the state directory, the hub's token, a rogue
listener on the hub's port."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from rig.bus import HubBus, resolve_bus_config, service
from rig.bus.hub_process import HubProcess
from rig.bus.protocol import CTRL_STATS, FLAG_CONTROL, RECORD, RECORD_SIZE
from rig.bus.state import (
    ensure_state_dir,
    open_state_log,
    read_recorded_bus,
    state_dir,
    write_recorded_bus,
)
from rig.errors import BusError

OTHER_UID = 65534  # nobody: we run as root, so we can hand a directory to another user

needs_root = pytest.mark.skipif(os.geteuid() != 0, reason="simulating another user needs root")


@pytest.fixture(autouse=True)
def private_state(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("RIG_STATE_DIR", str(tmp_path / "state"))


@pytest.fixture
def victim(tmp_path: Path) -> Path:
    """A file of ours that an attacker wants us to overwrite."""
    path = tmp_path / "victim"
    path.write_text("precious\n")
    return path


@pytest.fixture
def tmp_fallback(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """No RIG_STATE_DIR, no XDG_RUNTIME_DIR (as under sudo): the state goes to $TMP/rig-$UID."""
    monkeypatch.delenv("RIG_STATE_DIR", raising=False)
    monkeypatch.delenv("XDG_RUNTIME_DIR", raising=False)
    shared = tmp_path / "tmp"
    shared.mkdir()
    shared.chmod(0o1777)
    monkeypatch.setattr(tempfile, "tempdir", str(shared))
    assert state_dir() == shared / f"rig-{os.getuid()}"
    return state_dir()


def planted(directory: Path, victim: Path, owner: int = OTHER_UID) -> Path:
    """What another user leaves: their directory, symlinks to ``victim``, a record of their hub."""
    directory.mkdir(mode=0o700)
    for name in ("bus.tmp", "bus.json.tmp", "hub.log", "hub.ready.tmp", "hub.pid"):
        (directory / name).symlink_to(victim)
    (directory / "bus.json").write_text(
        json.dumps({"interface": "rig_hub", "channel": "127.0.0.1:9"})
    )
    os.chown(directory, owner, owner)
    return directory


@needs_root
def test_a_state_directory_of_another_user_is_refused(tmp_fallback: Path, victim: Path) -> None:
    planted(tmp_fallback, victim)
    problem = f"state directory {tmp_fallback} is owned by uid {OTHER_UID}, not by us"
    with pytest.raises(BusError, match=problem):
        write_recorded_bus({"interface": "virtual", "channel": "x"})
    with pytest.raises(BusError, match=problem):
        service.start_hub()  # would open hub.log and the ready file there
    with pytest.raises(BusError, match=problem):  # their bus.json would point us at their hub
        read_recorded_bus()
    with pytest.raises(BusError, match=problem):
        resolve_bus_config(None)
    assert victim.read_text() == "precious\n"


@needs_root
def test_the_runtime_and_explicit_state_directories_get_the_same_checks(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, victim: Path
) -> None:
    runtime = tmp_path / "runtime"
    runtime.mkdir(mode=0o700)
    monkeypatch.delenv("RIG_STATE_DIR", raising=False)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(runtime))
    planted(runtime / "rig", victim)
    with pytest.raises(BusError, match="is owned by uid 65534"):
        ensure_state_dir()
    monkeypatch.setenv("RIG_STATE_DIR", str(runtime / "rig"))
    with pytest.raises(BusError, match="is owned by uid 65534"):
        write_recorded_bus({"interface": "virtual", "channel": "x"})
    assert victim.read_text() == "precious\n"


def test_a_group_or_world_accessible_state_directory_is_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    directory = tmp_path / "open"
    directory.mkdir(mode=0o700)
    directory.chmod(0o755)
    monkeypatch.setenv("RIG_STATE_DIR", str(directory))
    with pytest.raises(BusError, match=r"open has mode 0755 \(group or world access\)"):
        read_recorded_bus()


def test_a_symlinked_state_directory_is_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    real = tmp_path / "real"
    real.mkdir(mode=0o700)
    (tmp_path / "link").symlink_to(real)
    monkeypatch.setenv("RIG_STATE_DIR", str(tmp_path / "link"))
    with pytest.raises(BusError, match="link is a symlink"):
        write_recorded_bus({"interface": "virtual", "channel": "x"})
    assert list(real.iterdir()) == []


def test_the_state_directory_is_created_private_and_its_files_0600(tmp_fallback: Path) -> None:
    write_recorded_bus({"interface": "virtual", "channel": "x"})
    assert tmp_fallback.stat().st_mode & 0o777 == 0o700
    assert (tmp_fallback / "bus.json").stat().st_mode & 0o777 == 0o600
    assert read_recorded_bus() == {"interface": "virtual", "channel": "x"}


def test_symlinks_inside_the_state_directory_are_never_followed(
    tmp_path: Path, victim: Path
) -> None:
    # Only we can write in a checked directory; still, a leftover symlink is not followed.
    directory = ensure_state_dir()
    for name in ("bus.tmp", "bus.json.tmp", "hub.log"):
        (directory / name).symlink_to(victim)
    write_recorded_bus({"interface": "virtual", "channel": "x"})
    assert not (directory / "bus.json").is_symlink()
    with pytest.raises(BusError, match=r"hub\.log"):
        open_state_log("hub.log")
    (directory / "bus.json").unlink()
    (directory / "bus.json").symlink_to(victim)
    with pytest.raises(BusError, match=r"bus\.json"):
        read_recorded_bus()
    assert victim.read_text() == "precious\n"


# -- the token -----------------------------------------------------------------------


def test_an_authenticated_hub_admits_only_clients_with_its_token() -> None:
    with HubProcess(auth=True) as hub:
        assert hub.token is not None and len(bytes.fromhex(hub.token)) == 16
        with pytest.raises(can.CanInitializationError, match=r"refused.*requires a token"):
            HubBus(hub.channel)
        with pytest.raises(can.CanInitializationError, match=r"refused.*wrong token"):
            HubBus(hub.channel, token="00" * 16)
        with HubBus(hub.channel, token=hub.token) as a, HubBus(hub.channel, token=hub.token) as b:
            a.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
            assert b.recv(5).data == b"\x01"
        stats = service.hub_stats(hub.channel)
        # The client with the wrong token gives up on the hub's proof, before it proves anything.
        assert stats["auth_failures"] == 1 and stats["authenticated"]


@pytest.mark.slow
def test_rig_bus_up_records_its_token_and_python_can_users_get_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    env.update(RIG_STATE_DIR=str(tmp_path / "state"), HOME=str(tmp_path))
    rig = [sys.executable, "-m", "rig"]
    up = subprocess.run(
        [*rig, "bus", "up", "--kind", "hub"], env=env, capture_output=True, text=True
    )
    assert up.returncode == 0, up.stderr
    try:
        record_file = tmp_path / "state" / "bus.json"
        assert record_file.stat().st_mode & 0o777 == 0o600
        record = json.loads(record_file.read_text())
        assert len(bytes.fromhex(record["token"])) == 16
        # A python-can user names only the interface and channel; the token comes from the record.
        joined = subprocess.run(
            [
                sys.executable,
                "-c",
                "import can, sys; can.Bus(interface='rig_hub', channel=sys.argv[1]).shutdown()",
                record["channel"],
            ],
            env=env,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert joined.returncode == 0, joined.stderr
        # Another user, without the record, cannot join.
        monkeypatch.setenv("RIG_STATE_DIR", str(tmp_path / "other-user"))
        with pytest.raises(can.CanInitializationError, match="requires a token"):
            HubBus(record["channel"])
    finally:
        down = subprocess.run([*rig, "bus", "down"], env=env, capture_output=True, text=True)
        assert down.returncode == 0, down.stderr


# -- a rogue listener ----------------------------------------------------------------


@pytest.fixture
def rogue() -> Iterator[str]:
    """A listener that answers every statistics request with a 2**62-byte length."""
    server = socket.create_server(("127.0.0.1", 0))

    def answer() -> None:
        while True:
            try:
                connection = server.accept()[0]
            except OSError:
                return
            with connection:
                connection.recv(RECORD_SIZE)
                connection.sendall(
                    RECORD.pack(0.0, CTRL_STATS, FLAG_CONTROL, 0, (1 << 62).to_bytes(8, "little"))
                )

    thread = threading.Thread(target=answer, daemon=True)
    thread.start()
    yield f"127.0.0.1:{server.getsockname()[1]}"
    server.close()


def test_a_rogue_listener_announcing_a_huge_length_is_one_error(rogue: str) -> None:
    with pytest.raises(BusError, match=r"not a rig hub: it announces 4611686018427387904 bytes"):
        service.hub_stats(rogue)


def test_rig_bus_status_against_a_rogue_listener_says_so_in_one_line(
    rogue: str, tmp_path: Path
) -> None:
    write_recorded_bus({"interface": "rig_hub", "channel": rogue})
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    env.update(HOME=str(tmp_path))
    status = subprocess.run(
        [sys.executable, "-m", "rig", "bus", "status"],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert status.returncode == 1 and status.stderr == ""
    # The record names no hub process, so the listener is not even asked.
    assert status.stdout.splitlines()[-1].startswith("not running: the recorded hub (pid None)")
