"""``rig campaign`` end to end: bus bring-up, logs with metadata, and no process left behind."""

from __future__ import annotations

import itertools
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rig.bus.hub_process import HubProcess
from rig.campaign import Supervisor
from rig.logio import read_sidecar

pytestmark = pytest.mark.slow


def started_pids(lines: list[str]) -> dict[str, int]:
    return {
        m[1]: int(m[2]) for line in lines if (m := re.search(r"started (.+) \(pid (\d+)\)", line))
    }


def assert_gone(pid: int) -> None:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return
    state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    assert state == "Z", f"process {pid} is still running (state {state})"


def test_campaign_brings_up_the_bus_and_writes_logs(isolated):
    out = isolated / "out"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "rig",
            "campaign",
            "-o",
            str(out),
            "--presets",
            "mpc-slow",
            "apc-slow",
            "--no-progress",
            "--seed",
            "5",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert "brought up loopback hub" in done.stderr and "took down loopback hub" in done.stderr
    assert not (isolated / "state" / "bus.json").exists()
    for index, preset in enumerate(("mpc-slow", "apc-slow")):
        log = out / f"{preset}.log"
        assert log.stat().st_size > 0
        meta = read_sidecar(log)
        assert meta["experiment"]["preset"] == preset
        assert meta["experiment"]["profile"]["kind"] == preset.split("-")[0]
        assert meta["tcu"]["seed"] == 5 + index
        config = meta["tcu"]["config"]  # the TCU's configuration as a document, no argv words
        assert config["failsafe_pcsv"] == 10.0 and config["failsafe_sol"] == 0.0
        assert config["clock"] == "lockstep" and "options" not in meta["tcu"]
        assert meta["plant"]
        assert re.search(rf"^{preset}\s+2000\s", done.stdout, re.M)
    hub_pid = int(re.search(r"brought up loopback hub \S+ \(pid (\d+)\)", done.stderr)[1])
    for pid in (hub_pid, *started_pids(done.stderr.splitlines()).values()):
        assert_gone(pid)


@pytest.fixture
def running_campaign(isolated):
    """A long campaign (mpc-id) on a private hub, returned once its logger and TCU are ready.

    The campaign reports ``ready`` (with its children's pids) through rig.status.
    """
    with HubProcess() as hub, Supervisor(ready_timeout=120.0, stop_timeout=60.0) as sup:
        campaign = sup.start(
            "rig campaign",
            [
                sys.executable,
                "-m",
                "rig",
                "campaign",
                "-o",
                str(isolated / "out"),
                "--presets",
                "mpc-id",
                "-i",
                "rig_hub",
                "-c",
                hub.channel,
                "--no-progress",
            ],
            stop_signal=signal.SIGINT,  # what Ctrl-C sends
        )
        yield sup, campaign


def test_campaign_ctrl_c_leaves_no_process(running_campaign):
    sup, campaign = running_campaign
    children = campaign.ready_event.fields["pids"]
    assert {"rig log (mpc-id)", "rig tcu (mpc-id)"} <= children.keys()
    assert sup.stop(campaign) == 130
    assert "interrupted" in campaign.last_words()
    for pid in children.values():
        assert_gone(pid)


def test_campaign_fails_clearly_when_the_tcu_dies(running_campaign):
    _, campaign = running_campaign
    children = campaign.ready_event.fields["pids"]
    os.kill(children["rig tcu (mpc-id)"], signal.SIGKILL)
    assert campaign.popen.wait(120) == 1
    message = campaign.last_words()
    assert "experiment mpc-id" in message and "rig tcu (mpc-id) exited with code -9" in message
    assert not any("Traceback" in line for line in campaign.output())
    for pid in children.values():
        assert_gone(pid)


def test_campaign_killed_outright_takes_its_children_and_keeps_the_log(running_campaign, isolated):
    """SIGKILL gives the campaign no exit path: its children get SIGTERM from the kernel instead."""
    _, campaign = running_campaign
    children = campaign.ready_event.fields["pids"]
    os.kill(campaign.pid, signal.SIGKILL)
    assert campaign.popen.wait(30) == -signal.SIGKILL
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline and any(alive(pid) for pid in children.values()):
        time.sleep(0.1)
    for pid in children.values():
        assert_gone(pid)
    logs = list((isolated / "out").glob("mpc-id*.log"))
    assert logs and logs[0].stat().st_size > 0, "the logger lost what it had recorded"


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"


def campaign_argv(out, *presets: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "rig",
        "campaign",
        "-o",
        str(out),
        "--presets",
        *(presets or ["mpc-slow"]),
        "--no-progress",
    ]


def test_two_campaigns_without_a_bus_each_get_a_private_one(isolated):
    """The second starts once the first's bus is up and runs while the first does.

    Neither joins the other's bus, and neither takes the other's down.
    """
    first_presets = ("mpc-slow", "apc-slow", "mpc-step")
    with Supervisor(ready_timeout=120.0, stop_timeout=60.0) as sup:
        first = sup.start("first campaign", campaign_argv(isolated / "a", *first_presets))
        second = sup.start("second campaign", campaign_argv(isolated / "b"))
        assert first.popen.wait(300) == 0, "\n".join(first.output())
        assert second.popen.wait(300) == 0, "\n".join(second.output())
        hubs = []
        for campaign in (first, second):
            said = "\n".join(campaign.output())
            up = re.search(r"brought up loopback hub (\S+) \(pid (\d+)\)", said)
            assert up and f"took down loopback hub {up[1]}" in said, said
            hubs.append((up[1], int(up[2])))
        assert [e["preset"] for e in first.result()["experiments"]] == list(first_presets)
        assert [e["preset"] for e in second.result()["experiments"]] == ["mpc-slow"]
    assert hubs[0][0] != hubs[1][0], "the second campaign joined the first one's hub"
    for _, pid in hubs:
        assert_gone(pid)
    assert not (isolated / "state" / "bus.json").exists()


def test_a_campaign_uses_a_bus_brought_up_by_hand_and_leaves_it_up(isolated):
    rig = [sys.executable, "-m", "rig"]
    up = subprocess.run([*rig, "bus", "up", "--kind", "hub"], capture_output=True, text=True)
    assert up.returncode == 0, up.stderr
    try:
        done = subprocess.run(
            campaign_argv(isolated / "out"), capture_output=True, text=True, timeout=300
        )
        assert done.returncode == 0, done.stderr
        assert "brought up" not in done.stderr and "took down" not in done.stderr
        status = subprocess.run([*rig, "bus", "status"], capture_output=True, text=True)
        assert status.returncode == 0 and "loopback hub" in status.stdout + status.stderr
    finally:
        subprocess.run([*rig, "bus", "down"], capture_output=True, text=True)


def write_commands(
    path: Path, ticks: list[int], answers: list[int] | None = None, copies: int = 1
) -> Path:
    """A log of a command per tick of ``ticks`` and an answer per tick of ``answers`` (default:
    the same ticks), each answer frame written ``copies`` times (a ``repeat`` fault's TCU)."""
    from rig.codec import Codec
    from rig.logio import open_writer

    codec, writer = Codec(), open_writer(path)
    commands = [
        ("HIL_DutyCmd", {"PCSV_Duty": 10.0, "SOL_Duty": 100.0, "Cmd_Tick": t}) for t in ticks
    ]
    replies = [
        ("TCU_Pressure", {"P_Eff": 1.0, "P_Line": 6.0, "Step_Tick": t})
        for t in (ticks if answers is None else answers)
    ]
    for k, (name, signals) in enumerate(
        frame for pair in itertools.zip_longest(commands, replies) for frame in pair if frame
    ):
        msg = codec.encode(name, signals)
        msg.timestamp = 100.0 + 0.005 * k
        for _ in range(copies if name == "TCU_Pressure" else 1):
            writer.on_message_received(msg)
    writer.stop()
    return path


def test_check_log_says_when_another_sender_is_on_the_bus(tmp_path):
    from rig.campaign import check_log
    from rig.codec import Codec
    from rig.errors import ExperimentError
    from rig.excite import ExciteResult

    sent = ExciteResult("mpc-slow", "lockstep", steps=3, answers=3, bad_answers=0, wall_s=0.1)
    own = write_commands(tmp_path / "own.log", [0, 1, 2])
    assert check_log(own, sent, "lockstep", Codec()) == 6  # frames in the log
    shared = write_commands(tmp_path / "shared.log", [0, 0, 1, 1, 2, 2])  # a second campaign's
    with pytest.raises(ExperimentError, match="another sender is on the bus"):
        check_log(shared, sent, "lockstep", Codec())
    short = write_commands(tmp_path / "short.log", [0, 1])
    with pytest.raises(ExperimentError) as failed:
        check_log(short, sent, "lockstep", Codec())
    assert "another sender" not in str(failed.value)


def with_faults(log: Path, *kinds: str) -> Path:
    """``log`` with a campaign's sidecar naming the TCU's faults of ``kinds``."""
    from rig.campaign import CampaignConfig
    from rig.campaign.campaign import experiment_meta
    from rig.faults.spec import FaultSpec
    from rig.logio import write_sidecar
    from rig.profiles import build_profile

    faults = [FaultSpec(kind, onset=0.0, magnitude=1.0) for kind in kinds]
    config = CampaignConfig(out_dir=log.parent)
    write_sidecar(log, experiment_meta(config, build_profile("mpc-slow"), 0, 0, faults))
    return log


def test_check_log_takes_the_doubled_answers_of_a_repeat_fault_but_not_a_second_sender(tmp_path):
    from rig.campaign import check_log
    from rig.codec import Codec
    from rig.errors import ExperimentError
    from rig.excite import ExciteResult

    sent = ExciteResult("mpc-slow", "lockstep", steps=3, answers=3, bad_answers=0, wall_s=0.1)
    doubled = write_commands(tmp_path / "doubled.log", [0, 1, 2], copies=2)
    with pytest.raises(ExperimentError, match=r"6 TCU_Pressure answers .* another sender"):
        check_log(doubled, sent, "lockstep", Codec())  # no repeat fault: two senders
    with pytest.raises(ExperimentError, match="another sender"):
        check_log(with_faults(doubled, "drop"), sent, "lockstep", Codec())
    assert check_log(with_faults(doubled, "offset", "repeat"), sent, "lockstep", Codec()) == 9

    # a second TCU answering the same ticks: same tick, but its own counter and CRC
    second = write_commands(tmp_path / "second.log", [0, 1, 2], answers=[0, 0, 1, 1, 2, 2])
    with pytest.raises(ExperimentError, match=r"6 TCU_Pressure answers .* another sender"):
        check_log(with_faults(second, "repeat"), sent, "lockstep", Codec())
    # a second campaign's commands stay refused under a repeat fault too
    shared = write_commands(tmp_path / "shared.log", [0, 0, 1, 1, 2, 2], copies=2)
    with pytest.raises(ExperimentError, match=r"6 HIL_DutyCmd frames .* another sender"):
        check_log(with_faults(shared, "repeat"), sent, "lockstep", Codec())
    # and a lost answer is not hidden by one repeated
    lost = write_commands(tmp_path / "lost.log", [0, 1, 2], answers=[0, 2], copies=2)
    with pytest.raises(ExperimentError, match=r"recorded 2 TCU_Pressure answers for 3 steps$"):
        check_log(with_faults(lost, "repeat"), sent, "lockstep", Codec())


def test_a_lockstep_fault_campaign_with_the_repeat_fault_passes_its_log_check(isolated):
    """Separate rig tcu --fault repeat and rig log processes: every answer sent twice is
    recorded twice, and the log check counts each once."""
    from rig.campaign import CampaignConfig, run_campaign
    from rig.campaign.faultplan import FaultExperiment
    from rig.codec import Codec
    from rig.faults.spec import FaultSpec
    from rig.logio import read_frames

    config = CampaignConfig(
        out_dir=isolated / "out",
        fault_plan=[FaultExperiment("apc-step", (FaultSpec("repeat", onset=0.5, magnitude=0.5),))],
        durations={"apc-step": 2.0},
        progress=False,
    )
    (record,) = run_campaign(config, report=lambda line: None)
    codec = Codec()
    answers = [
        bytes(msg.data)
        for msg in read_frames(record.log_path)
        if msg.arbitration_id == codec.frame_id("TCU_Pressure")
    ]
    copies = sum(a == b for a, b in itertools.pairwise(answers))
    assert record.result.steps == 200 and record.result.answers == 200
    assert 0 < copies < 200 and len(answers) == 200 + copies  # every extra one a copy
