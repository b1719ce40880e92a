"""rig demo: Ctrl-C mid-run leaves no process behind; a failing stage is named."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rig.demo.demo import STAGES, Stage
from rig.demo.result import DemoResult
from rig.errors import ExperimentError, LogFormatError, StageError
from rig.status import READY, STATUS_FILE_ENV, last_event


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
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)


@pytest.mark.slow
def test_ctrl_c_mid_run_stops_every_process(tmp_path, demo_env):
    env, marker = demo_env
    status = tmp_path / "demo-status.jsonl"
    env[STATUS_FILE_ENV] = str(status)  # the demo reports ready once its first TCU and logger are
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
    deadline = time.monotonic() + 180
    try:
        while (ready := last_event(status, READY)) is None and demo.poll() is None:
            assert time.monotonic() < deadline, "rig demo reported no ready within 180 s"
            time.sleep(0.2)
        assert ready is not None, demo.communicate()[1]
        assert set(ready.fields["pids"]) == {"rig log (mpc-id)", "rig tcu (mpc-id)"}
        assert len(rig_processes(marker)) >= 4  # demo, hub, logger, TCU at least
        demo.send_signal(signal.SIGINT)
        _, rest = demo.communicate(timeout=60)
    finally:
        if demo.poll() is None:
            demo.kill()
    assert demo.returncode == 130, rest
    assert "Traceback" not in rest
    deadline = time.monotonic() + 10
    while rig_processes(marker) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert rig_processes(marker) == []


@pytest.mark.slow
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


def run_stage(name: str, error: BaseException) -> BaseException:
    """What leaves a :class:`Stage` named ``name`` when ``error`` is raised inside it."""
    said: list[str] = []
    with pytest.raises(BaseException) as left, Stage(name, DemoResult(), said.append):
        raise error
    assert said == [f"[{STAGES.index(name) + 1}/{len(STAGES)}] {name}"]
    return left.value


def test_a_stage_names_itself_in_a_typed_error():
    error = run_stage("observer", LogFormatError("x.log: truncated"))
    assert isinstance(error, StageError) and isinstance(error, ExperimentError)
    assert (error.stage, error.reason) == ("observer", "x.log: truncated")
    assert str(error) == "stage 'observer' failed: x.log: truncated"


def test_a_stage_wraps_an_error_that_merely_reads_like_a_stage_error():
    """Recognised by type: a message starting with "stage '" is not taken for one."""
    error = run_stage("bus", ExperimentError("stage 'x' of the hub's log: gone"))
    assert isinstance(error, StageError) and error.stage == "bus"


def test_a_stage_error_from_an_inner_stage_passes_unchanged():
    inner = StageError("identification", "no APC log")
    assert run_stage("observer", inner) is inner


def test_a_non_rig_error_and_an_interrupt_pass_unchanged():
    bug = ZeroDivisionError("bug")
    assert run_stage("bus", bug) is bug
    interrupt = KeyboardInterrupt()
    assert run_stage("bus", interrupt) is interrupt


def test_the_report_does_not_import_the_demo_run():
    probe = "import json, sys, rig.demo.report; print(json.dumps('rig.demo.demo' in sys.modules))"
    done = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout) is False
