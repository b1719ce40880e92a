"""``rig log`` never loses a recorded log: an existing file is refused without --force, replaced
only once the new recording is under way, a full disk leaves a valid .blf whose sidecar counts
what it holds, and an interrupted .mf4 recording can be recovered from its journal."""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import can
import pytest
import test_logger
from test_logger import Logger, _file_size_limit, send, sequence, settle, wait_for

from rig.errors import LogFormatError
from rig.logio import read_frames, read_sidecar, write_sidecar
from rig.logio.recorder import recover_journal

pytestmark = pytest.mark.slow

hub = test_logger.hub
loggers = test_logger.loggers


def rig(*argv: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "rig", *argv], capture_output=True, text=True, timeout=120, cwd=cwd
    )


def error_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if "error" in line]


def old_log(path: Path, frames: int = 5000) -> bytes:
    """An earlier recording at ``path`` (with its sidecar); returns its bytes."""
    with can.Logger(str(path)) as writer:
        for k in range(frames):
            writer.on_message_received(
                can.Message(arbitration_id=0x123, data=k.to_bytes(4, "little"), timestamp=k * 0.01)
            )
    write_sidecar(path, {"frames_recorded": frames, "experiment": {"preset": "old"}})
    return path.read_bytes()


def test_an_existing_log_is_refused_without_force_and_kept_when_no_bus_is_reachable(tmp_path):
    path = tmp_path / "bench.asc"
    before = old_log(path)
    sidecar = read_sidecar(path)
    done = rig("log", "-o", str(path), "-i", "rig_hub", "-c", "127.0.0.1:1")
    assert done.returncode != 0 and "Traceback" not in done.stderr
    assert error_lines(done.stderr) == [
        f"rig log: error: {path}: exists; use --force to replace it (it is kept until the new "
        "recording has ended cleanly), or choose another name"
    ]
    # --force with no bus: the bus is opened first, so nothing is touched
    done = rig("log", "--force", "-o", str(path), "-i", "rig_hub", "-c", "127.0.0.1:1")
    assert done.returncode == 3 and "cannot open rig_hub 127.0.0.1:1" in done.stderr
    assert path.read_bytes() == before and read_sidecar(path) == sidecar
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bench.asc", "bench.asc.json"]


def test_force_replaces_only_once_the_new_recording_is_under_way(
    hub, loggers: list[Logger], tmp_path: Path
) -> None:
    path = tmp_path / "run.log"
    before = old_log(path)
    aside = tmp_path / "run.replaced.log"
    loggers.append(logger := Logger(hub, path, "--force"))
    assert aside.read_bytes() == before and read_sidecar(aside)["experiment"] == {"preset": "old"}
    send(hub, 0, 100)
    settle(hub, 100)
    code, _, err = logger.finish(signal.SIGTERM)
    assert code == 0, err
    assert sequence(path) == [*range(100), 100] and read_sidecar(path)["frames_recorded"] == 101
    assert "experiment" not in read_sidecar(path)
    assert not aside.exists() and not Path(f"{aside}.json").exists()


def test_sigkill_during_a_forced_recording_keeps_both_logs(
    hub, loggers: list[Logger], tmp_path: Path
) -> None:
    path = tmp_path / "run.blf"
    before = old_log(path)
    loggers.append(logger := Logger(hub, path, "--force"))
    send(hub, 0, 2000)
    wait_for(lambda: len(sequence(path)) == 2000, "the first frames flushed")
    logger.process.kill()
    logger.process.wait()
    assert (tmp_path / "run.replaced.blf").read_bytes() == before
    assert sequence(path) == list(range(2000))
    # the next --force refuses rather than overwrite the kept log
    done = rig("log", "--force", "-o", str(path), "-i", "rig_hub", "-c", hub.channel)
    assert done.returncode != 0
    assert error_lines(done.stderr) == [
        f"rig log: error: {tmp_path / 'run.replaced.blf'}: exists (left by an interrupted "
        "--force recording); move it away first"
    ]


def test_a_full_disk_leaves_a_valid_blf_and_a_true_frame_count(
    hub, loggers: list[Logger], tmp_path: Path
) -> None:
    output = tmp_path / "full.blf"
    loggers.append(logger := Logger(hub, output, preexec_fn=_file_size_limit))
    send(hub, 0, 1000)
    # The logger creates the file before its BLF header reaches the disk (on a loaded machine
    # a poll can fall in between); from the header on, the file must always read.
    wait_for(
        lambda: (
            output.exists()
            and output.stat().st_size > can.io.blf.FILE_HEADER_SIZE
            and len(sequence(output)) == 1000
        ),
        "the first frames flushed",
    )
    send(hub, 1000, 40_000)  # far past the 100 kB limit, even compressed
    code, out, err = logger.finish(signum=None)
    assert code != 0 and "Traceback" not in err
    (error,) = [line for line in err.splitlines() if "error" in line]
    assert "File too large" in error and str(output) in error
    frames = list(can.BLFReader(str(output)))  # python-can itself reads it to the end
    recorded = sequence(output)
    assert len(frames) == len(recorded) >= 1000 and recorded == list(range(len(recorded)))
    assert (
        f"the log keeps the {len(recorded)} frames flushed before ({output.stat().st_size} bytes)"
        in error
    )
    assert read_sidecar(output)["frames_recorded"] == len(recorded)
    assert f"{len(recorded)} frames recorded" in out
    assert logger.result is not None and logger.result.fields["frames_recorded"] == len(recorded)


def test_an_interrupted_mf4_recording_points_to_its_journal_and_is_recovered(
    hub, loggers: list[Logger], tmp_path: Path
) -> None:
    output = tmp_path / "x.mf4"
    journal = tmp_path / "x.mf4.journal.log"
    loggers.append(logger := Logger(hub, output))
    send(hub, 0, 3000)
    wait_for(lambda: journal.exists() and len(sequence(journal)) == 3000, "the journal flushed")
    logger.process.kill()
    logger.process.wait()
    done = rig("export", str(output), "-o", str(tmp_path / "x.csv"))
    assert done.returncode != 0 and "Traceback" not in done.stderr
    assert error_lines(done.stderr) == [
        f"rig export: error: {output}: no such log file, but {journal} holds the frames of an "
        f"interrupted recording: rig log --recover {output}"
    ]
    # recording again at that name would overwrite the journal: refused
    done = rig("log", "--force", "-o", str(output), "-i", "rig_hub", "-c", hub.channel)
    assert done.returncode != 0 and f"run rig log --recover {output} first" in done.stderr
    done = rig("log", "--recover", str(output))
    assert done.returncode == 0, done.stderr
    assert "3000 frames recovered" in done.stdout
    assert sequence(output) == list(range(3000)) and not journal.exists()
    assert read_sidecar(output)["frames_recorded"] == 3000
    with pytest.raises(LogFormatError, match="no journal"):
        recover_journal(output)


def test_a_truncated_mf4_is_one_line_without_asammdf_noise(tmp_path: Path) -> None:
    path = tmp_path / "cut.mf4"
    with can.Logger(str(path)) as writer:
        for k in range(2000):
            writer.on_message_received(can.Message(arbitration_id=0x100, timestamp=k * 0.01))
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    done = rig("export", str(path), "-o", str(tmp_path / "cut.csv"))
    assert done.returncode != 0
    assert done.stderr.strip().splitlines() == [
        line for line in done.stderr.strip().splitlines() if line.startswith("rig export: error:")
    ], done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and str(path) in done.stderr
    with pytest.raises(LogFormatError, match=r"unreadable \.mf4 log"):
        list(read_frames(path))


def test_a_log_that_cannot_be_created_puts_the_replaced_one_back(tmp_path: Path) -> None:
    from rig.logio.replace import ReplacedLog

    path = tmp_path / "run.log"
    before = old_log(path)
    replaced = ReplacedLog.check(path, force=True)
    replaced.set_aside()
    assert not path.exists() and (tmp_path / "run.replaced.log").read_bytes() == before
    replaced.restore()
    assert path.read_bytes() == before and read_sidecar(path)["frames_recorded"] == 5000
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.log", "run.log.json"]


@pytest.mark.parametrize("suffix", [".blf", ".mf4"])
def test_two_rig_logs_to_one_name_the_second_fails_in_one_line(
    hub, loggers: list[Logger], tmp_path: Path, suffix: str
) -> None:
    """Two ``rig log -o same`` at once, both past their existence check: the one that creates
    the file records; the other fails in one line and leaves the file and sidecar alone (for
    .mf4: the journal, created exclusively too)."""
    from test_adversarial_log import RIG_LOG, _SlowHub

    path = tmp_path / f"same{suffix}"
    slow = _SlowHub()
    try:
        second = subprocess.Popen(
            [*RIG_LOG, "-o", str(path), "-i", "rig_hub", "-c", slow.channel],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            assert slow.hello_received.wait(90), "the second rig log never connected"
            loggers.append(first := Logger(hub, path))  # checked after the second, created first
            slow.acknowledge.set()
            _, err = second.communicate(timeout=60)
        finally:
            if second.poll() is None:
                second.kill()
                second.communicate()
    finally:
        slow.close()
    created = tmp_path / f"same{suffix}{'.journal.log' if suffix == '.mf4' else ''}"
    assert second.returncode == 2 and "Traceback" not in err
    assert error_lines(err) == [
        f"rig log: error: {created}: exists (created by someone else meanwhile?); not overwritten"
    ]
    send(hub, 0, 500)
    settle(hub, 500)
    code, _, err = first.finish(signal.SIGTERM)
    assert code == 0, err
    assert sequence(path) == [*range(500), 500] and read_sidecar(path)["frames_recorded"] == 501
