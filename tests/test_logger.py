"""``rig log`` as a separate process on the loopback hub: no loss on SIGTERM, readable after
SIGKILL, rotation, sidecar, E2E gaps, full disk, lost bus, bad input."""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from rig import status
from rig.bus import HubBus
from rig.bus.hub_process import HubProcess
from rig.bus.service import hub_stats
from rig.errors import LogFormatError
from rig.logio import read_frames, read_sidecar

pytestmark = pytest.mark.slow

SENDER = r"""
import sys, can
bus = can.Bus(interface="rig_hub", channel=sys.argv[1])
start, stop = int(sys.argv[2]), int(sys.argv[3])
for seq in range(start, stop):
    data = seq.to_bytes(4, "little") + bytes(4)
    bus.send(can.Message(arbitration_id=0x400 + seq % 16, is_extended_id=False, data=data))
bus.shutdown()
"""


@pytest.fixture
def hub() -> Iterator[HubProcess]:
    with HubProcess() as process:
        yield process


class Logger:
    """A ``rig log`` child process; always killed at the end of the test."""

    def __init__(self, hub: HubProcess, output: Path, *extra: str, preexec_fn=None) -> None:
        self.status = output.parent / f"{output.name}.status"
        self.process = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "rig",
                "log",
                "-o",
                str(output),
                "-i",
                "rig_hub",
                "-c",
                hub.channel,
                *extra,
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            preexec_fn=preexec_fn,
            env={**os.environ, status.STATUS_FILE_ENV: str(self.status)},
        )
        wait_for(
            lambda: self.ready is not None or self.process.poll() is not None,
            "rig log ready",
            timeout=90,
        )
        if self.ready is None:
            raise AssertionError(
                f"rig log exited with {self.process.returncode}: {self.process.communicate()[1]}"
            )

    @property
    def ready(self) -> status.StatusEvent | None:
        return status.last_event(self.status, status.READY)

    @property
    def result(self) -> status.StatusEvent | None:
        return status.last_event(self.status, status.RESULT)

    def finish(self, signum: int | None = signal.SIGTERM) -> tuple[int, str, str]:
        if signum is not None:
            self.process.send_signal(signum)
        out, err = self.process.communicate(timeout=60)
        return self.process.returncode, out, err

    def kill(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
            self.process.communicate()


@pytest.fixture
def loggers() -> Iterator[list[Logger]]:
    started: list[Logger] = []
    yield started
    for logger in started:
        logger.kill()


def wait_for(condition, what: str, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def send(hub: HubProcess, start: int, stop: int) -> None:
    subprocess.run(
        [sys.executable, "-c", SENDER, hub.channel, str(start), str(stop)], check=True, timeout=120
    )


def sequence(path: Path) -> list[int]:
    return [int.from_bytes(m.data[:4], "little") for m in read_frames(path)]


def settle(hub: HubProcess, total: int) -> None:
    """Wait until a witness client received the last frame: the hub has handed every frame on."""
    with HubBus(hub.channel) as witness:
        with HubBus(hub.channel) as marker:
            marker.send(
                can.Message(
                    arbitration_id=0x7FF, is_extended_id=False, data=total.to_bytes(4, "little")
                )
            )
        message = witness.recv(30)
        assert message is not None and message.arbitration_id == 0x7FF


@pytest.mark.parametrize("suffix", [".log", ".mf4"])
def test_sigterm_loses_no_frame(
    hub: HubProcess, loggers: list[Logger], tmp_path: Path, suffix: str
) -> None:
    output = tmp_path / f"run{suffix}"
    loggers.append(
        logger := Logger(hub, output, "--meta", json.dumps({"experiment": {"preset": "x"}}))
    )
    ready = logger.ready
    assert ready is not None
    assert ready.fields == {"path": str(output), "bus": f"loopback hub {hub.channel}"}
    send(hub, 0, 20_000)
    settle(hub, 20_000)
    code, out, err = logger.finish(signal.SIGTERM)
    assert code == 0, err
    assert "rig log: ready: recording loopback hub" in err
    assert sequence(output) == [*range(20_000), 20_000]
    assert f"20001 frames recorded to {output}" in out
    meta = read_sidecar(output)
    assert meta["frames_recorded"] == 20_001 and meta["bus"] == f"loopback hub {hub.channel}"
    assert meta["experiment"] == {"preset": "x"} and len(meta["dbc"]["sha256"]) == 64
    assert meta["error"] is None and meta["format"] == suffix
    assert not (tmp_path / f"run{suffix}.journal.log").exists()
    result = logger.result
    assert result is not None and result.fields["frames_recorded"] == 20_001
    assert result.fields["path"] == str(output) and result.fields["gaps"] == 0
    assert result.fields["error"] is None


def test_sigint_stops_cleanly_too(hub: HubProcess, loggers: list[Logger], tmp_path: Path) -> None:
    output = tmp_path / "int.asc"
    loggers.append(logger := Logger(hub, output))
    send(hub, 0, 1000)
    settle(hub, 1000)
    code, _, err = logger.finish(signal.SIGINT)
    assert code == 0, err
    assert sequence(output) == [*range(1000), 1000]


@pytest.mark.parametrize("suffix", [".log", ".blf"])
def test_sigkill_mid_stream_leaves_a_readable_file(
    hub: HubProcess, loggers: list[Logger], tmp_path: Path, suffix: str
) -> None:
    output = tmp_path / f"killed{suffix}"
    loggers.append(logger := Logger(hub, output))
    send(hub, 0, 5000)
    wait_for(
        lambda: output.stat().st_size > 0 and len(sequence(output)) == 5000,
        "the first frames flushed",
    )
    sender = subprocess.Popen([sys.executable, "-c", SENDER, hub.channel, "5000", "400000"])
    try:
        wait_for(lambda: hub_stats(hub.channel)["frames_relayed"] > 20_000, "traffic")
        logger.process.kill()
        logger.process.wait()
    finally:
        sender.kill()
        sender.wait()
    recorded = sequence(output)  # readable: whole records only
    assert len(recorded) >= 5000 and recorded == list(range(len(recorded)))


def test_rotation_with_file_size(hub: HubProcess, loggers: list[Logger], tmp_path: Path) -> None:
    output = tmp_path / "rot.log"
    loggers.append(logger := Logger(hub, output, "--file-size", "50000"))
    send(hub, 0, 10_000)
    settle(hub, 10_000)
    code, _, err = logger.finish()
    assert code == 0, err
    files = read_sidecar(output)["files"]
    assert len(files) >= 5 and files[-1] == str(output)
    assert [seq for name in files for seq in sequence(Path(name))] == [*range(10_000), 10_000]


def test_e2e_counter_gaps_are_reported(
    hub: HubProcess, loggers: list[Logger], tmp_path: Path
) -> None:
    codec_module = pytest.importorskip("rig.codec")
    codec = codec_module.Codec()
    output = tmp_path / "e2e.log"
    loggers.append(logger := Logger(hub, output))
    with HubBus(hub.channel) as bus:
        for counter in (0, 1, 2, 5, 6):  # counters 3 and 4 missing: one gap
            bus.send(
                codec.encode(
                    "HIL_DutyCmd",
                    {"PCSV_Duty": 10.0, "SOL_Duty": 20.0, "Cmd_Tick": counter},
                    counter=counter,
                )
            )
    settle(hub, 5)
    code, out, err = logger.finish()
    assert code == 0, err
    assert "1 E2E counter gaps" in out
    e2e = read_sidecar(output)["e2e"]
    assert e2e["gaps"] == {"HIL_DutyCmd": 1} and e2e["frames_missing_in_gaps"] == {"HIL_DutyCmd": 2}
    assert e2e["frames_checked"] == {"HIL_DutyCmd": 5}


def _file_size_limit() -> None:
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, 100_000))


def test_full_disk_keeps_earlier_data(
    hub: HubProcess, loggers: list[Logger], tmp_path: Path
) -> None:
    output = tmp_path / "full.log"
    loggers.append(logger := Logger(hub, output, preexec_fn=_file_size_limit))
    send(hub, 0, 1000)  # ~40 kB: fits
    wait_for(
        lambda: output.stat().st_size > 0 and len(sequence(output)) == 1000,
        "the first frames flushed",
    )
    send(hub, 1000, 10_000)  # exceeds the 100 kB limit
    code, _, err = logger.finish(signum=None)
    assert code != 0
    errors = [line for line in err.splitlines() if "error" in line]
    assert len(errors) == 1 and "File too large" in errors[0] and str(output) in errors[0]
    assert "Traceback" not in err
    recorded = sequence(output)
    assert len(recorded) >= 1000 and recorded == list(range(len(recorded)))
    assert "File too large" in read_sidecar(output)["error"]


def test_lost_bus_flushes_and_exits_non_zero(
    hub: HubProcess, loggers: list[Logger], tmp_path: Path
) -> None:
    output = tmp_path / "lost.log"
    loggers.append(logger := Logger(hub, output))
    send(hub, 0, 3000)
    settle(hub, 3000)
    hub.kill()
    code, out, err = logger.finish(signum=None)
    assert code == 3 and "bus lost" in err and "Traceback" not in err
    assert sequence(output) == [*range(3000), 3000]
    assert "3001 frames recorded" in out and "bus lost" in read_sidecar(output)["error"]


def rig_log(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "rig", "log", *argv], capture_output=True, text=True, timeout=120
    )


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["-o", "x.txt", "-i", "virtual"], "cannot write '.txt'"),
        (["-o", "/no/such/dir/x.log", "-i", "virtual"], "does not exist"),
        (["-o", "x.log", "-i", "virtual", "--meta", "{not json"], "--meta: not valid JSON"),
        (["-o", "x.log", "-i", "rig_hub", "-c", "127.0.0.1:1"], "cannot open rig_hub 127.0.0.1:1"),
    ],
)
def test_bad_input_is_one_line(tmp_path: Path, argv: list[str], message: str) -> None:
    argv = [str(tmp_path / a) if a in ("x.txt", "x.log") else a for a in argv]
    result = rig_log(*argv)
    assert result.returncode != 0
    assert message in result.stderr and "Traceback" not in result.stderr
    assert len([line for line in result.stderr.splitlines() if "error" in line]) == 1


def test_meta_from_a_file(hub: HubProcess, loggers: list[Logger], tmp_path: Path) -> None:
    meta = tmp_path / "meta.json"
    meta.write_text(json.dumps({"plant": {"k": 1.5}}))
    output = tmp_path / "meta.log"
    loggers.append(logger := Logger(hub, output, "--meta", str(meta)))
    code, _, err = logger.finish()
    assert code == 0, err
    assert (
        read_sidecar(output)["plant"] == {"k": 1.5} and read_sidecar(output)["frames_recorded"] == 0
    )
    assert list(read_frames(output)) == []


def test_read_frames_error_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "broken.log"
    path.write_text("nonsense\n")
    with pytest.raises(LogFormatError, match=r"broken\.log"):
        list(read_frames(path))
