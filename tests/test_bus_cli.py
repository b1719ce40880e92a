"""``rig bus up | down | status`` as a user runs them, in an isolated state directory."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from rig.bus.service import hub_stats

pytestmark = pytest.mark.slow


@pytest.fixture
def env(tmp_path: Path) -> dict[str, str]:
    environment = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    environment.update(RIG_STATE_DIR=str(tmp_path / "state"), HOME=str(tmp_path))
    return environment


def rig(env: dict[str, str], *argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "rig", *argv], env=env, capture_output=True, text=True, timeout=120
    )


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return (
        Path(f"/proc/{pid}").exists()
        and "Z" not in Path(f"/proc/{pid}/stat").read_text().split()[2]
    )


def test_up_status_down(env: dict[str, str], tmp_path: Path) -> None:
    status = rig(env, "bus", "status")
    assert status.returncode == 1 and "rig bus up" in status.stdout
    pid = None
    try:
        up = rig(env, "bus", "up", "--kind", "hub")
        assert up.returncode == 0, up.stderr
        record = json.loads((tmp_path / "state" / "bus.json").read_text())
        pid, channel = record["pid"], record["channel"]
        assert channel.startswith("127.0.0.1:") and pid_alive(pid)
        assert (tmp_path / "state" / "hub.pid").read_text().strip() == str(pid)
        assert "listening on 127.0.0.1" in (tmp_path / "state" / "hub.log").read_text()
        again = rig(env, "bus", "up")
        assert again.returncode == 0 and "already up" in again.stdout and channel in again.stdout
        status = rig(env, "bus", "status")
        assert status.returncode == 0
        assert f"loopback hub {channel}: pid {pid}, 0 clients, 0 frames relayed" in status.stdout
        assert hub_stats(channel)["pid"] == pid
        down = rig(env, "bus", "down")
        assert down.returncode == 0 and "stopped" in down.stdout
        assert not pid_alive(pid)
        status = rig(env, "bus", "status")
        assert status.returncode == 1
        assert rig(env, "bus", "down").stdout.strip() == "no bus was up"
    finally:
        if pid is not None and pid_alive(pid):
            os.kill(pid, 9)


def test_status_reports_python_can_configuration_first(env: dict[str, str]) -> None:
    env.update(CAN_INTERFACE="virtual", CAN_CHANNEL="from_env")
    status = rig(env, "bus", "status")
    assert (
        status.returncode == 0
        and "bus: virtual from_env (from python-can configuration)" in status.stdout
    )


def test_status_of_a_dead_recorded_hub_fails(env: dict[str, str], tmp_path: Path) -> None:
    (tmp_path / "state").mkdir(mode=0o700)
    (tmp_path / "state" / "bus.json").write_text(
        json.dumps({"interface": "rig_hub", "channel": "127.0.0.1:1"})
    )
    status = rig(env, "bus", "status")
    assert status.returncode == 1 and "not running" in status.stdout
