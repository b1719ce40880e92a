"""rig demo: Ctrl-C mid-run leaves no process behind; a failing stage is named."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest


def rig_processes(marker: str) -> list[int]:
    """Live processes whose environment carries ``marker`` (every child of the demo inherits it)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            environ = (entry / "environ").read_bytes()
            state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if marker.encode() in environ and state != "Z":
            found.append(int(entry.name))
    return found


@pytest.fixture
def demo_env(tmp_path):
    marker = f"RIG_TEST_MARKER={tmp_path.name}"
    env = dict(os.environ, RIG_STATE_DIR=str(tmp_path / "state"), RIG_TEST_MARKER=tmp_path.name)
    for key in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE"):
        env.pop(key, None)
    yield env, marker
    for pid in rig_processes(marker):  # never leave anything behind, even when the test fails
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def test_ctrl_c_mid_run_stops_every_process(tmp_path, demo_env):
    env, marker = demo_env
    demo = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "rig",
            "demo",
            "--quick",
            "--no-progress",
            "-o",
            str(tmp_path / "out"),
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    seen = []
    deadline = time.monotonic() + 180
    try:
        for line in demo.stderr:  # wait until the TCU and logger of the first experiment are up
            seen.append(line)
            if "rig tcu (mpc-id) is ready" in line or time.monotonic() > deadline:
                break
        assert any("is ready" in line for line in seen), "".join(seen[-20:])
        assert len(rig_processes(marker)) >= 3  # demo, hub, logger, TCU at least
        demo.send_signal(signal.SIGINT)
        _, rest = demo.communicate(timeout=60)
    finally:
        if demo.poll() is None:
            demo.kill()
    assert demo.returncode == 130, "".join(seen) + rest
    assert "Traceback" not in rest
    deadline = time.monotonic() + 10
    while rig_processes(marker) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert rig_processes(marker) == []


def test_a_failing_stage_is_named_with_a_non_zero_exit(tmp_path, demo_env):
    env, _ = demo_env
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "rig",
            "demo",
            "--quick",
            "-o",
            str(tmp_path / "out"),
            "-i",
            "rig_hub",
            "-c",
            "127.0.0.1:9",
        ],  # nothing listens there
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode != 0
    last = done.stderr.strip().splitlines()[-1]
    assert last.startswith("rig demo: error: stage 'bus' failed:"), done.stderr
    assert "Traceback" not in done.stderr
