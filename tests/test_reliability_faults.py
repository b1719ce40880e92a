"""The rig under faults: the TCU killed and restarted mid-experiment, the bus hub killed,
a full disk under the campaign's logger.

Every process runs under a :class:`rig.campaign.Supervisor` (its own process group,
killed at the end of the test whatever happens); every wait has a timeout. The
measured figures (dead time, recovery in steps and ms, time to exit) are printed on
a ``measured:`` line (``pytest -s``) and stated in docs/reliability.md.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import can
import pytest
import test_rig_multiprocess
from benchmark_scripts import load_benchmark
from test_campaign import assert_gone, started_pids
from test_rig_multiprocess import STATUS_ID, hub_args, wait_for

from rig.bus import open_bus
from rig.bus.hub_process import HubProcess
from rig.campaign import Supervisor
from rig.codec import Codec
from rig.logio import read_frames, read_sidecar

pytestmark = pytest.mark.slow

flood = load_benchmark("flood")
hub = test_rig_multiprocess.hub
supervisor = test_rig_multiprocess.supervisor


def wait_until(condition, what: str, timeout: float, poll: float = 0.05):
    deadline = time.monotonic() + timeout
    while not (value := condition()):
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(poll)
    return value


def decoded(codec: Codec, frames: list[can.Message], name: str) -> list[tuple[float, dict]]:
    """``(timestamp, signals)`` of every ``name`` frame; each must pass its E2E check."""
    frame_id = codec.frame_id(name)
    return [(m.timestamp, codec.decode(m).signals) for m in frames if m.arbitration_id == frame_id]


def frames_recorded(child) -> int:
    said = re.search(r"(\d+) frames recorded", "\n".join(child.output()))
    assert said, f"{child.name} did not report the frames it recorded: {child.output()}"
    return int(said[1])


def error_lines(lines: list[str]) -> list[str]:
    return [line for line in lines if ": error: " in line]


# -- the TCU killed and restarted ------------------------------------------------------


class ObserverWatch:
    """Counts the observer's valid answers (``Pred_Valid`` and ``Sim_Valid``) seen on the bus."""

    def __init__(self, bus: can.BusABC, codec: Codec) -> None:
        self.bus, self.codec = bus, codec
        self.obs_id = codec.frame_id("OBS_Pressure")
        self.valid = 0

    def until_valid(self, count: int, timeout: float) -> None:
        self.valid = 0
        deadline = time.monotonic() + timeout
        while self.valid < count:
            if time.monotonic() > deadline:
                raise AssertionError(
                    f"only {self.valid} valid OBS_Pressure frames within {timeout:g} s"
                )
            msg = self.bus.recv(0.1)
            if msg is not None and msg.arbitration_id == self.obs_id:
                signals = self.codec.decode(msg).signals
                self.valid += bool(signals["Pred_Valid"] and signals["Sim_Valid"])


def test_tcu_killed_and_restarted_mid_experiment(hub, supervisor, isolated):
    """Realtime: the logger records across the TCU's death; the observer goes invalid, recovers."""
    codec = Codec()
    log_path = isolated / "restart.log"
    models = flood.write_models(isolated / "models")
    logger = supervisor.start_rig("rig log", ["log", *hub_args(hub), "-o", str(log_path)])
    observer = supervisor.start_rig(
        "rig observe", ["observe", *hub_args(hub), "--models", str(models)]
    )
    tcu_argv = ["tcu", *hub_args(hub), "--clock", "realtime", "--seed", "3"]
    with open_bus(None, interface="rig_hub", channel=hub.channel) as bus:
        tcu = supervisor.start_rig("rig tcu", tcu_argv)
        wait_for(bus, STATUS_ID)
        excite = supervisor.start_rig(
            "rig excite",
            [
                "excite",
                "multisine",
                "--duration",
                "300",
                "--seed",
                "2",
                "--clock",
                "realtime",
                "--no-progress",
                *hub_args(hub),
            ],
            ready=False,
            stop_signal=signal.SIGINT,
        )
        watch = ObserverWatch(bus, codec)
        watch.until_valid(50, timeout=60)
        tcu.signal_group(signal.SIGKILL)
        assert tcu.popen.wait(10) == -signal.SIGKILL
        supervisor.stop(tcu)
        restarted = supervisor.start_rig("rig tcu (restarted)", tcu_argv)
        watch.until_valid(50, timeout=60)
        assert excite.returncode is None  # the sender never noticed: realtime needs no answers
        assert supervisor.stop(excite) == 130
        assert supervisor.stop(restarted) == 0
        assert supervisor.stop(observer) == 0
    observer_summary = next(
        line for line in observer.output() if "stopped: frames processed" in line
    )
    time.sleep(0.3)
    assert supervisor.stop(logger) == 0

    frames = list(read_frames(log_path))  # the file is valid: it reads to the end
    assert frames_recorded(logger) == len(frames)
    commands = decoded(codec, frames, "HIL_DutyCmd")
    assert [int(s["Cmd_Tick"]) for _, s in commands] == list(
        range(len(commands))
    )  # none lost, gap or not
    pressures = decoded(codec, frames, "TCU_Pressure")
    ticks = [int(s["Step_Tick"]) for _, s in pressures]
    restarts = [i for i in range(1, len(ticks)) if ticks[i] < ticks[i - 1]]
    assert len(restarts) == 1, f"expected one restart of Step_Tick, found {len(restarts)}"
    first_new = restarts[0]
    assert (
        ticks[first_new] <= 5 and ticks[first_new - 1] >= 50
    )  # recorded before and after the death
    killed_at, back_at = pressures[first_new - 1][0], pressures[first_new][0]
    lost_commands = sum(1 for ts, _ in commands if killed_at < ts < back_at)

    answers = decoded(codec, frames, "OBS_Pressure")
    before = [s for ts, s in answers if ts < back_at]
    after = [(ts, s) for ts, s in answers if ts > back_at]
    assert any(s["Pred_Valid"] and s["Sim_Valid"] for s in before)
    assert not after[0][1]["Pred_Valid"] and not after[0][1]["Sim_Valid"], (
        "valid right after the TCU restarted"
    )
    recovered = next(i for i, (_, s) in enumerate(after) if s["Pred_Valid"] and s["Sim_Valid"])
    first_pred = next(i for i, (_, s) in enumerate(after) if s["Pred_Valid"])
    assert all(not s["Sim_Valid"] for _, s in after[:recovered])
    gaps = int(re.search(r"gaps (\d+)", observer_summary)[1])
    assert gaps >= 1
    print(
        f"\nmeasured: TCU dead {1e3 * (back_at - killed_at):.0f} ms ({lost_commands} commands "
        f"unanswered, all {len(commands)} commands and {len(frames)} frames logged); observer: "
        f"Pred_Valid after {first_pred} steps, Sim_Valid after {recovered} steps = "
        f"{1e3 * (after[recovered][0] - back_at):.0f} ms after the first TCU_Pressure of the "
        f"restarted TCU; {observer_summary.split(': ', 1)[1]}"
    )


def test_campaign_on_its_own_bus_fails_clearly_when_the_tcu_dies(isolated):
    """On top of test_campaign: the bus it brought up is taken down, the error is one line,
    the finished experiment's log is intact and the broken one reads up to the kill."""
    out = isolated / "out"
    with Supervisor(ready_timeout=120.0, stop_timeout=60.0) as sup:
        campaign = sup.start(
            "rig campaign",
            [
                sys.executable,
                "-m",
                "rig",
                "campaign",
                "-o",
                str(out),
                "--presets",
                "mpc-slow",
                "mpc-id",
                "--no-progress",
            ],
            stop_signal=signal.SIGINT,
        )
        lines = campaign.output()
        hub_pid = int(re.search(r"brought up loopback hub \S+ \(pid (\d+)\)", "\n".join(lines))[1])
        broken_log = out / "mpc-id.log"
        wait_until(
            # the campaign reports ready with its first experiment, mpc-slow: mpc-id comes next
            lambda: (
                "rig tcu (mpc-id)" in started_pids(campaign.output())
                and broken_log.exists()
                # a few hundred frames: past the first window of commands, so answered ones
                and broken_log.stat().st_size > 16_384
            ),
            "the first answered mpc-id steps on disk",
            60,
        )
        children = started_pids(campaign.output())
        os.kill(children["rig tcu (mpc-id)"], signal.SIGKILL)
        assert campaign.popen.wait(120) == 1
        lines = campaign.output()
    assert not any("Traceback" in line for line in lines)
    errors = error_lines(lines)
    assert errors == [lines[-1]], errors
    assert "experiment mpc-id" in errors[0] and "rig tcu (mpc-id) exited with code -9" in errors[0]
    for pid in (hub_pid, *children.values()):
        assert_gone(pid)
    assert not (isolated / "state" / "bus.json").exists()
    codec = Codec()
    finished = list(read_frames(out / "mpc-slow.log"))
    for name, tick in (("HIL_DutyCmd", "Cmd_Tick"), ("TCU_Pressure", "Step_Tick")):
        assert [int(s[tick]) for _, s in decoded(codec, finished, name)] == list(range(2000))
    assert read_sidecar(out / "mpc-slow.log")["frames_recorded"] == len(finished)
    broken = list(read_frames(out / "mpc-id.log"))
    commands = [int(s["Cmd_Tick"]) for _, s in decoded(codec, broken, "HIL_DutyCmd")]
    answers = [int(s["Step_Tick"]) for _, s in decoded(codec, broken, "TCU_Pressure")]
    assert commands == list(range(len(commands))) and answers == list(range(len(answers)))
    assert 0 < len(answers) <= len(commands) < 12_000
    assert read_sidecar(out / "mpc-id.log")["frames_recorded"] == len(broken)


# -- the hub killed --------------------------------------------------------------------


def test_hub_killed_every_daemon_notices(isolated, supervisor):
    """TCU, logger and sender exit non-zero saying so; the observer keeps retrying; the log keeps
    its frames."""
    codec = Codec()
    log_path = isolated / "hub.log"
    models = flood.write_models(isolated / "models")
    with HubProcess() as hub:
        logger = supervisor.start_rig("rig log", ["log", *hub_args(hub), "-o", str(log_path)])
        observer = supervisor.start_rig(
            "rig observe",
            ["observe", *hub_args(hub), "--models", str(models)],
        )
        with open_bus(None, interface="rig_hub", channel=hub.channel) as bus:
            tcu = supervisor.start_rig("rig tcu", ["tcu", *hub_args(hub), "--clock", "lockstep"])
            wait_for(bus, STATUS_ID)
        excite = supervisor.start_rig(
            "rig excite",
            ["excite", "multisine", "--duration", "3000", "--no-progress", *hub_args(hub)],
            ready=False,
        )
        wait_until(lambda: log_path.stat().st_size > 200_000, "the experiment under way", 60)
        hub.kill()
        killed = time.monotonic()
        exited: dict[str, float] = {}

        def all_noticed() -> bool:
            now = time.monotonic() - killed
            for child in (tcu, logger, excite):
                if child.name not in exited and child.returncode is not None:
                    exited[child.name] = now
            if "rig observe" not in exited and any(
                "retrying in" in line for line in observer.output()
            ):
                exited["rig observe"] = now
            return len(exited) == 4

        wait_until(all_noticed, "every process to notice the lost hub", 30, poll=0.01)
        assert (
            observer.returncode is None
        )  # it reconnects (test_observer_daemon: test_bus_loss_reconnects)
        assert any("bus lost" in line for line in observer.output())
    assert supervisor.stop(observer) == 0
    for child in (tcu, logger, excite):
        lines = child.output()
        assert child.returncode == 3, f"{child.name} exited with {child.returncode}: {lines}"
        assert not any("Traceback" in line for line in lines), lines
        assert any("bus lost" in line for line in lines), lines
    for child in (excite,):
        assert error_lines(child.output()) == [child.last_words()]
    frames = list(read_frames(log_path))
    assert frames_recorded(logger) == len(frames)
    assert "bus lost" in read_sidecar(log_path)["error"]
    commands = [int(s["Cmd_Tick"]) for _, s in decoded(codec, frames, "HIL_DutyCmd")]
    answers = [int(s["Step_Tick"]) for _, s in decoded(codec, frames, "TCU_Pressure")]
    assert commands == list(range(len(commands))) and answers == list(range(len(answers)))
    assert len(answers) <= len(commands) and len(answers) > 1000
    print(
        "\nmeasured: after the hub's SIGKILL: "
        + ", ".join(f"{name} {1e3 * s:.0f} ms" for name, s in exited.items())
        + f" (exited, or retrying for rig observe); the log kept {len(frames)} frames "
        f"({len(commands)} commands, {len(answers)} answers, contiguous)"
    )


# -- a full disk ------------------------------------------------------------------------


@pytest.fixture
def small_disk(tmp_path):
    """A 320 kB tmpfs (root only); skipped where it cannot be mounted."""
    mount_point = tmp_path / "disk"
    mount_point.mkdir()
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=320k", "tmpfs", str(mount_point)],
        capture_output=True,
        text=True,
        timeout=30,
    )
    if done.returncode != 0:
        pytest.skip(
            f"cannot mount a small tmpfs ({done.stderr.strip() or done.returncode}); "
            "tests/test_logger.py covers a full disk with RLIMIT_FSIZE"
        )
    try:
        yield mount_point
    finally:
        subprocess.run(["umount", "-l", str(mount_point)], capture_output=True, timeout=30)


def test_full_disk_under_the_campaign_logger(isolated, small_disk):
    """The disk fills during the second experiment: one clear error, the first log intact."""
    with HubProcess() as hub, Supervisor(ready_timeout=120.0, stop_timeout=60.0) as sup:
        campaign = sup.start(
            "rig campaign",
            [
                sys.executable,
                "-m",
                "rig",
                "campaign",
                "-o",
                str(small_disk),
                "--presets",
                "mpc-slow",
                "apc-slow",
                "--no-progress",
                *hub_args(hub),
            ],
            ready=False,
        )
        assert campaign.popen.wait(180) == 1
        lines = campaign.output()
    children = started_pids(lines)
    for pid in children.values():
        assert_gone(pid)
    assert not any("Traceback" in line for line in lines)
    errors = error_lines(lines)
    assert errors == [lines[-1]], lines
    assert "experiment apc-slow" in errors[0] and "rig log (apc-slow)" in errors[0]
    assert "No space left on device" in errors[0], errors[0]
    codec = Codec()
    finished = list(read_frames(small_disk / "mpc-slow.log"))
    for name, tick in (("HIL_DutyCmd", "Cmd_Tick"), ("TCU_Pressure", "Step_Tick")):
        assert [int(s[tick]) for _, s in decoded(codec, finished, name)] == list(range(2000))
    assert read_sidecar(small_disk / "mpc-slow.log")["frames_recorded"] == len(finished)
    partial = list(read_frames(small_disk / "apc-slow.log"))  # readable up to the last good flush
    commands = [int(s["Cmd_Tick"]) for _, s in decoded(codec, partial, "HIL_DutyCmd")]
    assert commands == list(range(len(commands))) and len(commands) < 2000
    print(
        f"\nmeasured: {len(finished)} frames of mpc-slow intact, {len(partial)} frames of "
        f"apc-slow kept ({len(commands)} of 2000 commands) on a 320 kB disk; {errors[0]}"
    )


def test_full_disk_under_a_blf_recording_leaves_a_valid_log(isolated, small_disk, supervisor):
    """A real ENOSPC under ``rig log -o x.blf``: the file is cut to its last good flush and stays
    valid for python-can itself; the sidecar counts the frames it holds."""
    log_path = small_disk / "x.blf"
    with HubProcess() as hub:
        logger = supervisor.start_rig("rig log", ["log", *hub_args(hub), "-o", str(log_path)])
        with open_bus(None, interface="rig_hub", channel=hub.channel) as bus:
            for k in range(80_000):  # random data: compresses badly, fills 320 kB quickly
                bus.send(
                    can.Message(arbitration_id=0x123, is_extended_id=False, data=os.urandom(8))
                )
                if k % 2000 == 0 and logger.returncode is not None:
                    break
                if k % 2000 == 0:
                    time.sleep(0.05)
        assert logger.popen.wait(60) == 2
    (error,) = error_lines(logger.output())
    assert "No space left on device" in error and str(log_path) in error
    frames = list(can.BLFReader(str(log_path)))
    assert len(frames) == len(list(read_frames(log_path))) > 0
    assert (
        f"keeps the {len(frames)} frames flushed before ({log_path.stat().st_size} bytes)" in error
    )
    assert read_sidecar(log_path)["frames_recorded"] == len(frames) == frames_recorded(logger)
    print(f"\nmeasured: {error}")


def test_full_disk_after_rotations_leaves_every_file_valid(isolated, small_disk, supervisor):
    """A real ENOSPC under ``rig log -o r.asc --file-size 60000`` after some rotations: the
    current file is cut to its own last good flush (no NUL bytes), every file reads, the frame
    count said (message, sidecar if it fits, result report) is what the files hold, and no
    temporary of the sidecar is left on the full disk."""
    log_path = small_disk / "r.asc"
    with HubProcess() as hub:
        logger = supervisor.start_rig(
            "rig log", ["log", *hub_args(hub), "-o", str(log_path), "--file-size", "60000"]
        )
        with open_bus(None, interface="rig_hub", channel=hub.channel) as bus:
            for k in range(80_000):
                bus.send(
                    can.Message(arbitration_id=0x123, is_extended_id=False, data=os.urandom(8))
                )
                if k % 1000 == 0 and logger.returncode is not None:
                    break
                if k % 1000 == 0:
                    time.sleep(0.05)
        assert logger.popen.wait(60) == 2
    (error,) = error_lines(logger.output())
    assert "No space left on device" in error and str(log_path) in error
    files = sorted(small_disk.glob("r*.asc"))
    assert len(files) > 1, f"no rotation before the disk was full: {files}"
    assert log_path.read_bytes().count(0) == 0
    held = sum(len(list(read_frames(name))) for name in files)
    assert f"the log {held} frames in {len(files)} files" in error
    assert frames_recorded(logger) == held
    sidecar = read_sidecar(log_path)
    if sidecar:  # written if the cut freed enough space
        assert sidecar["frames_recorded"] == held
        assert sorted(sidecar["files"]) == [str(name) for name in files]
    assert not list(small_disk.glob("*.tmp")) and not list(small_disk.glob(".*.tmp"))
    print(f"\nmeasured: {error}; sidecar written: {bool(sidecar)}")
