"""rig.bus unit tests (in-process): resolution order, describe_bus, supervise, vcan decisions."""

from __future__ import annotations

import argparse
import subprocess
from pathlib import Path

import can
import pytest

from rig.bus import (
    add_bus_arguments,
    describe_bus,
    open_bus,
    opener,
    resolve_bus_config,
    service,
    socketcan,
    supervise,
)
from rig.bus.protocol import parse_address
from rig.bus.state import read_recorded_bus, state_dir, write_recorded_bus
from rig.errors import BusError


@pytest.fixture(autouse=True)
def isolated(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """No python-can configuration, an empty HOME and state dir, no vcan0."""
    if any(Path(p).exists() for p in ("/etc/can.conf",)):
        pytest.skip("/etc/can.conf exists on this machine")
    for name in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(name, raising=False)
    home = tmp_path / "home"
    home.mkdir()
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.setenv("RIG_STATE_DIR", str(tmp_path / "state"))
    monkeypatch.setattr(opener, "socketcan_supported", lambda: False)
    return home


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_bus_arguments(parser)
    return parser.parse_args(argv)


def test_nothing_configured_tells_to_run_rig_bus_up() -> None:
    with pytest.raises(BusError, match="rig bus up"):
        resolve_bus_config(None)


def test_state_dir_honours_rig_state_dir(tmp_path: Path) -> None:
    assert state_dir() == tmp_path / "state"


def test_recorded_bus_is_the_default() -> None:
    write_recorded_bus({"interface": "virtual", "channel": "recorded"})
    config, source = resolve_bus_config(None)
    assert (config["interface"], config["channel"], source) == ("virtual", "recorded", "rig bus up")


def test_can_conf_beats_recorded_bus(isolated: Path) -> None:
    write_recorded_bus({"interface": "virtual", "channel": "recorded"})
    (isolated / "can.conf").write_text(
        "[default]\ninterface = virtual\nchannel = from_conf\nbitrate = 250000\n"
    )
    config, source = resolve_bus_config(None)
    assert (config["interface"], config["channel"], config["bitrate"]) == (
        "virtual",
        "from_conf",
        250000,
    )
    assert source == "python-can configuration"


def test_environment_beats_can_conf(isolated: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (isolated / "can.conf").write_text("[default]\ninterface = virtual\nchannel = from_conf\n")
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "from_env")
    config, _ = resolve_bus_config(None)
    assert config["channel"] == "from_env"


def test_flags_beat_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "socketcan")
    monkeypatch.setenv("CAN_CHANNEL", "can7")
    args = parse(
        [
            "-i",
            "virtual",
            "-c",
            "from_flags",
            "-b",
            "500000",
            "--bus-kwargs",
            "receive_own_messages=True",
        ]
    )
    config, source = resolve_bus_config(args)
    assert (config["interface"], config["channel"], config["bitrate"], source) == (
        "virtual",
        "from_flags",
        500000,
        "command line",
    )
    assert config["receive_own_messages"] is True


def test_channel_flag_alone_overrides_the_recorded_channel() -> None:
    write_recorded_bus({"interface": "virtual", "channel": "recorded"})
    config, _ = resolve_bus_config(parse(["-c", "other"]))
    assert (config["interface"], config["channel"]) == ("virtual", "other")


def test_existing_vcan0_is_the_last_resort(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(opener, "socketcan_supported", lambda: True)
    monkeypatch.setattr(opener, "interface_exists", lambda name: name == "vcan0")
    config, source = resolve_bus_config(None)
    assert (config["interface"], config["channel"], source) == (
        "socketcan",
        "vcan0",
        "existing vcan0",
    )


def test_unknown_interface_in_environment_is_a_bus_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "no_such_interface")
    with pytest.raises(BusError, match="no_such_interface"):
        resolve_bus_config(None)


def test_open_bus_and_describe_virtual(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "rigtest")
    with open_bus() as a, open_bus(receive_own_messages=True) as b:
        assert describe_bus(a) == "virtual rigtest"
        a.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
        assert b.recv(1.0).arbitration_id == 0x123


def test_open_bus_failure_is_one_bus_error() -> None:
    write_recorded_bus({"interface": "rig_hub", "channel": "127.0.0.1:1"})
    with pytest.raises(BusError, match=r"rig_hub 127\.0\.0\.1:1 .*rig bus up"):
        open_bus()


def test_parse_address() -> None:
    assert parse_address("127.0.0.1:29536") == ("127.0.0.1", 29536)
    assert parse_address("[::1]:5") == ("::1", 5)
    for bad in ("127.0.0.1", "host:port", "127.0.0.1:70000"):
        with pytest.raises(ValueError):
            parse_address(bad)


def _virtual() -> can.BusABC:
    return can.Bus(interface="virtual", channel="supervise", ignore_config=True)


def test_supervise_reconnects_after_a_lost_bus() -> None:
    opened: list[can.BusABC] = []

    def open_fn() -> can.BusABC:
        opened.append(_virtual())
        return opened[-1]

    def session(bus: can.BusABC) -> str:
        if len(opened) == 1:
            raise can.CanOperationError("connection lost")
        return "done"

    assert supervise(open_fn, session, reconnect=True, initial_backoff=0.01) == "done"
    assert len(opened) == 2
    assert all(bus._is_shutdown for bus in opened)


def test_supervise_without_reconnect_raises_bus_error() -> None:
    def session(bus: can.BusABC) -> None:
        raise can.CanOperationError("connection lost")

    with pytest.raises(BusError, match=r"bus lost .*connection lost"):
        supervise(_virtual, session, reconnect=False)


def test_supervise_retries_opening_with_backoff() -> None:
    attempts: list[int] = []

    def open_fn() -> can.BusABC:
        attempts.append(1)
        if len(attempts) < 3:
            raise BusError("hub not there yet")
        return _virtual()

    assert supervise(open_fn, lambda bus: 42, reconnect=True, initial_backoff=0.01) == 42
    assert len(attempts) == 3


# --- rig bus up: the SocketCAN decision logic (this kernel has no AF_CAN) ---------------------


@pytest.fixture
def fake_hub(monkeypatch: pytest.MonkeyPatch) -> list[dict]:
    started: list[dict] = []

    def start_hub(port: int = 0) -> dict:
        record = {"interface": "rig_hub", "channel": "127.0.0.1:4242"}
        started.append(record)
        write_recorded_bus(record)
        return record

    monkeypatch.setattr(service, "start_hub", start_hub)
    return started


def test_up_without_socketcan_starts_the_hub(
    monkeypatch: pytest.MonkeyPatch, fake_hub: list[dict]
) -> None:
    monkeypatch.setattr(socketcan, "socketcan_supported", lambda: False)
    result = service.bus_up("auto")
    assert result.record["interface"] == "rig_hub" and len(fake_hub) == 1
    assert "no SocketCAN" in result.notes[0]
    assert service.bus_down() == "loopback hub 127.0.0.1:4242 (pid ?)"
    with pytest.raises(BusError, match="no SocketCAN"):
        service.bus_up("socketcan")


def test_up_with_socketcan_creates_vcan0(
    monkeypatch: pytest.MonkeyPatch, fake_hub: list[dict]
) -> None:
    monkeypatch.setattr(socketcan, "socketcan_supported", lambda: True)
    monkeypatch.setattr(socketcan, "create_vcan", lambda name: True)
    result = service.bus_up("auto")
    assert result.record["interface"] == "socketcan" and result.record["channel"] == "vcan0"
    assert read_recorded_bus()["created"] is True and not fake_hub


def test_up_without_privilege_says_so_and_falls_back(
    monkeypatch: pytest.MonkeyPatch, fake_hub: list[dict]
) -> None:
    def refuse(name: str) -> bool:
        raise socketcan.PrivilegeError(
            f"ip link add {name} needs root; run: {socketcan.manual_commands(name)}"
        )

    monkeypatch.setattr(socketcan, "socketcan_supported", lambda: True)
    monkeypatch.setattr(socketcan, "create_vcan", refuse)
    result = service.bus_up("auto")
    assert result.record["interface"] == "rig_hub"
    assert (
        "needs root" in result.notes[0]
        and "sudo ip link add dev vcan0 type vcan" in result.notes[0]
    )
    service.bus_down()
    with pytest.raises(socketcan.PrivilegeError, match="needs root"):
        service.bus_up("socketcan")


def test_create_vcan_runs_ip_link(monkeypatch: pytest.MonkeyPatch) -> None:
    commands: list[list[str]] = []
    state = {"exists": False, "up": False}

    def run(command: list[str]) -> subprocess.CompletedProcess[str]:
        commands.append(command)
        if command[:3] == ["ip", "link", "add"]:
            state["exists"] = True
        if command[:4] == ["ip", "link", "set", "up"]:
            state["up"] = True
        return subprocess.CompletedProcess(command, 0, "", "")

    monkeypatch.setattr(socketcan.shutil, "which", lambda name: f"/sbin/{name}")
    monkeypatch.setattr(socketcan, "_run", run)
    monkeypatch.setattr(socketcan, "interface_exists", lambda name: state["exists"])
    monkeypatch.setattr(socketcan, "interface_is_up", lambda name: state["up"])
    assert socketcan.create_vcan("vcan0") is True
    assert commands == [
        ["modprobe", "vcan"],
        ["ip", "link", "add", "dev", "vcan0", "type", "vcan"],
        ["ip", "link", "set", "up", "vcan0"],
    ]
    commands.clear()
    assert socketcan.create_vcan("vcan0") is False and commands == []


def test_create_vcan_without_privilege(monkeypatch: pytest.MonkeyPatch) -> None:
    def run(command: list[str]) -> subprocess.CompletedProcess[str]:
        return subprocess.CompletedProcess(
            command, 2, "", "RTNETLINK answers: Operation not permitted\n"
        )

    monkeypatch.setattr(socketcan.shutil, "which", lambda name: f"/sbin/{name}")
    monkeypatch.setattr(socketcan, "_run", run)
    monkeypatch.setattr(socketcan, "interface_exists", lambda name: False)
    with pytest.raises(
        socketcan.PrivilegeError, match=r"Operation not permitted.*sudo modprobe vcan"
    ):
        socketcan.create_vcan("vcan0")


def test_this_kernel_has_no_socketcan_or_vcan0_exists() -> None:
    # The real probe: either AF_CAN works, or it reports False without raising.
    assert socketcan.socketcan_supported() in (True, False)
