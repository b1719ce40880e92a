"""Typed status reports: rig.status on the child's side, the Supervisor on the other.

The children here are small stand-ins that call rig.status themselves, so the
supervisor's side of the contract is checked apart from any rig subcommand.
"""

from __future__ import annotations

import os
import stat
import sys
import textwrap

import pytest

from rig.campaign import Supervisor
from rig.errors import ExperimentError
from rig.status import (
    READY,
    RESULT,
    STATUS_FILE_ENV,
    last_event,
    read_events,
    report_ready,
    report_result,
)


def stand_in(body: str) -> list[str]:
    """``python -c`` running ``body`` with rig.status, signal, sys and time imported."""
    prelude = "import signal, subprocess, sys, time\nfrom rig.status import *\n"
    return [sys.executable, "-c", prelude + textwrap.dedent(body)]


#: Reports ready with a field, then on SIGTERM reports its result and exits 0.
SERVES = """
    def stop(signum, frame):
        report_result(steps=3, commands={"accepted": 3})
        sys.exit(0)
    signal.signal(signal.SIGTERM, stop)
    print("starting", flush=True)
    report_ready(channel="127.0.0.1:1")
    time.sleep(60)
"""


def test_report_without_a_status_file_does_nothing(tmp_path, monkeypatch):
    monkeypatch.delenv(STATUS_FILE_ENV, raising=False)
    monkeypatch.chdir(tmp_path)
    report_ready(x=1)
    assert list(tmp_path.iterdir()) == []


def test_reports_read_back_in_order_and_a_partial_line_waits(tmp_path, monkeypatch):
    path = tmp_path / "status.jsonl"
    monkeypatch.setenv(STATUS_FILE_ENV, str(path))
    report_ready(port=5)
    report_result(frames_recorded=7, path="x.log")
    with path.open("a") as file:
        file.write('{"event": "result", "pid": 1, "frames_re')  # still being written
    events = read_events(path)
    assert [(e.event, e.pid, e.fields) for e in events] == [
        (READY, os.getpid(), {"port": 5}),
        (RESULT, os.getpid(), {"frames_recorded": 7, "path": "x.log"}),
    ]
    assert last_event(path, RESULT).fields["frames_recorded"] == 7
    assert last_event(tmp_path / "missing", READY) is None


def test_a_status_file_symlink_is_not_written_through(tmp_path, monkeypatch):
    target = tmp_path / "precious"
    target.write_text("keep\n")
    (tmp_path / "status.jsonl").symlink_to(target)
    monkeypatch.setenv(STATUS_FILE_ENV, str(tmp_path / "status.jsonl"))
    with pytest.raises(OSError):
        report_ready()
    assert target.read_text() == "keep\n"


def test_supervisor_waits_for_the_ready_report_and_exposes_the_result():
    with Supervisor(ready_timeout=60.0) as sup:
        child = sup.start("stand-in", stand_in(SERVES))
        assert child.ready_event is not None
        assert child.ready_event.fields == {"channel": "127.0.0.1:1"}
        assert child.result() is None  # still running
        assert sup.stop(child) == 0
        assert child.result() == {"steps": 3, "commands": {"accepted": 3}}


def test_each_child_reports_into_its_own_file_in_a_private_directory():
    with Supervisor(ready_timeout=60.0) as sup:
        first = sup.start("first", stand_in(SERVES))
        second = sup.start("second", stand_in(SERVES))
        assert first.status_file != second.status_file
        directory = first.status_file.parent
        assert directory == second.status_file.parent
        info = directory.stat()
        assert info.st_uid == os.getuid() and stat.S_IMODE(info.st_mode) == 0o700
        assert [e.pid for e in read_events(first.status_file)] == [first.pid]
    assert not directory.exists()


def test_a_ready_line_on_stdout_is_not_a_ready_report():
    """Nothing is scraped from the child's output: printing "ready" does not make it ready."""
    with Supervisor(ready_timeout=1.0) as sup, pytest.raises(ExperimentError) as failed:
        sup.start(
            "talker", stand_in("print('rig tcu: ready on vcan0', flush=True)\ntime.sleep(60)")
        )
    message = str(failed.value)
    assert message == "talker not ready within 1 s: rig tcu: ready on vcan0"


def test_a_child_dying_before_ready_is_one_line_with_its_last_words():
    with Supervisor(ready_timeout=60.0) as sup, pytest.raises(ExperimentError) as failed:
        sup.start(
            "dier",
            stand_in("print('rig x: error: no bus at 127.0.0.1:9', file=sys.stderr)\nsys.exit(3)"),
        )
    assert str(failed.value) == (
        "dier exited with code 3 before it was ready: rig x: error: no bus at 127.0.0.1:9"
    )


def test_a_grandchild_report_does_not_count_as_the_child_ready():
    """A process the child starts inherits RIG_STATUS_FILE; only the child's own report counts."""
    body = """
        grandchild = "from rig.status import report_ready; report_ready()"
        subprocess.run([sys.executable, "-c", grandchild])
        print("grandchild reported", flush=True)
        time.sleep(60)
    """
    with (
        Supervisor(ready_timeout=3.0) as sup,
        pytest.raises(ExperimentError, match="not ready within 3 s: grandchild reported"),
    ):
        sup.start("parent", stand_in(body))


def test_a_child_started_without_ready_is_not_waited_for():
    with Supervisor(ready_timeout=60.0) as sup:
        child = sup.start("quiet", stand_in("time.sleep(60)"), ready=False)
        assert child.ready_event is None and child.returncode is None


def test_a_result_report_without_a_required_field_is_one_line_naming_it():
    from rig.campaign.campaign import reported_result

    with Supervisor(ready_timeout=60.0) as sup:
        child = sup.start("rig log (x)", stand_in("report_ready()\nreport_result(path='x.log')"))
        child.popen.wait(60)
        with pytest.raises(ExperimentError) as failed:
            reported_result(child, "frames_recorded")
        assert str(failed.value) == "rig log (x)'s result report lacks frames_recorded"
        silent = sup.start("rig tcu (x)", stand_in("report_ready()"))
        silent.popen.wait(60)
        with pytest.raises(ExperimentError, match=r"rig tcu \(x\) stopped without its result"):
            reported_result(silent, "steps")
