"""The TCU's command checks, failsafe and frames, without a bus; the drift-free schedule."""

from __future__ import annotations

import can
import pytest

from rig.codec import Codec
from rig.tcu import DeadlineSchedule, JitterStats, TcuConfig, TcuCore
from rig.tcu.core import COMMAND, signal_modulus


class RecordingPlant:
    """Test double: records the duties each step was run with, returns them as pressures."""

    def __init__(self) -> None:
        self.applied: list[tuple[float, float]] = []

    def step(self, pcsv: float, sol: float) -> tuple[float, float]:
        self.applied.append((pcsv, sol))
        return pcsv / 10, sol / 100


@pytest.fixture
def codec() -> Codec:
    return Codec()


@pytest.fixture
def core() -> TcuCore:
    return TcuCore(RecordingPlant(), TcuConfig(clock="lockstep"))


def command(
    codec: Codec,
    pcsv: float = 20.0,
    sol: float = 50.0,
    tick: int | None = None,
    counter: int | None = None,
    check_range: bool = True,
) -> can.Message:
    """A ``HIL_DutyCmd``; its tick is ``counter`` unless given (0 without either)."""
    if tick is None:
        tick = counter or 0
    return codec.encode(
        COMMAND,
        {"PCSV_Duty": pcsv, "SOL_Duty": sol, "Cmd_Tick": tick},
        counter=counter,
        check_range=check_range,
    )


def test_valid_command_is_applied_and_answered(core, codec):
    cmd = core.receive(command(codec, 25.0, 60.0, tick=7), now=0.0)
    assert (cmd.pcsv_duty, cmd.sol_duty, cmd.tick) == pytest.approx((25.0, 60.0, 7))
    result = core.step(cmd, step_tick=cmd.tick)
    answer = codec.decode(result.frames[0])
    assert answer.name == "TCU_Pressure"
    assert answer.signals["Step_Tick"] == 7
    assert answer.signals["Failsafe_Active"] == 0 and answer.signals["Cmd_Rejected"] == 0
    assert answer.signals["P_Line"] == pytest.approx(2.5, abs=1e-3)
    assert core.plant.applied == [(pytest.approx(25.0), pytest.approx(60.0))]
    assert core.stats.accepted == 1


def test_rejects_are_counted_by_reason(core, codec):
    good = command(codec, counter=0)
    assert core.receive(good, 0.0) is not None
    bad_crc = command(codec, counter=1)
    bad_crc.data[0] ^= 0xFF
    short = can.Message(
        arbitration_id=codec.frame_id(COMMAND),
        data=bytes(command(codec, counter=1).data[:5]),
        is_extended_id=False,
    )
    out_of_range = command(codec, pcsv=150.0, counter=1, check_range=False)
    repeated = command(codec, counter=0)
    for msg in (bad_crc, short, out_of_range, repeated):
        assert core.receive(msg, 0.001) is None
    s = core.stats
    assert (s.accepted, s.rej_crc, s.rej_dlc, s.rej_range, s.rej_counter, s.repeated) == (
        1,
        1,
        1,
        1,
        1,
        1,
    )
    # the next in-sequence command is still accepted, and the answer flags the rejects
    cmd = core.receive(command(codec, counter=1), 0.002)
    assert cmd is not None
    assert codec.decode(core.step(cmd).frames[0]).signals["Cmd_Rejected"] == 1
    assert codec.decode(core.step(cmd).frames[0]).signals["Cmd_Rejected"] == 0


def test_skipped_counter_is_counted_but_applied(core, codec):
    assert core.receive(command(codec, counter=3), 0.0) is not None
    cmd = core.receive(command(codec, pcsv=12.0, counter=6), 0.001)
    assert cmd is not None and cmd.pcsv_duty == pytest.approx(12.0)
    assert (
        core.stats.rej_counter,
        core.stats.skipped,
        core.stats.repeated,
        core.stats.accepted,
    ) == (1, 1, 0, 2)


def test_counter_resynchronises_after_timeout(core, codec):
    assert core.receive(command(codec, counter=5), 0.0) is not None
    # a restarted sender begins again at counter 5 (or anywhere) after a silence
    assert core.receive(command(codec, counter=5), 1.0) is not None
    assert core.stats.rej_counter == 0


def test_other_frames_are_ignored(core, codec):
    for msg in (
        can.Message(arbitration_id=0x7FF, data=b"\x00" * 8, is_extended_id=False),
        can.Message(arbitration_id=codec.frame_id(COMMAND), data=b"\x00" * 8, is_extended_id=True),
        can.Message(
            arbitration_id=codec.frame_id(COMMAND), is_error_frame=True, is_extended_id=False
        ),
    ):
        assert core.receive(msg, 0.0) is None
    assert core.stats.other_frames == 3 and core.stats.rejected == 0


def test_remote_frame_on_the_command_id_is_a_dlc_reject(core, codec):
    msg = can.Message(
        arbitration_id=codec.frame_id(COMMAND), is_remote_frame=True, dlc=8, is_extended_id=False
    )
    assert core.receive(msg, 0.0) is None
    assert core.stats.rej_dlc == 1


def test_failsafe_duties_and_timeout(codec):
    core = TcuCore(
        RecordingPlant(), TcuConfig(failsafe_pcsv=12.0, failsafe_sol=3.0, timeout_s=0.05)
    )
    assert core.command_timed_out(0.0)  # no command yet: failsafe from the start
    answer = codec.decode(core.step(None).frames[0]).signals
    assert answer["Failsafe_Active"] == 1 and answer["Cmd_Timeout"] == 1
    assert core.plant.applied[-1] == (12.0, 3.0)
    core.receive(command(codec), now=1.0)
    assert not core.command_timed_out(1.04)
    assert core.command_timed_out(1.051)


def test_status_every_ten_steps(core, codec):
    cmd = core.receive(command(codec), 0.0)
    names = [[codec.decode(f).name for f in core.step(cmd, step_tick=k).frames] for k in range(20)]
    assert (
        names[9] == names[19] == ["TCU_Pressure", "TCU_Status", "TCU_CmdStats", "TCU_FaultStatus"]
    )
    assert all(n == ["TCU_Pressure"] for i, n in enumerate(names) if i not in (9, 19))
    status = core.status_frames(jitter_p99_s=0.0004, overruns=2)
    signals = codec.decode(status[0]).signals
    assert signals["Plant_Time"] == pytest.approx(0.2)
    assert signals["Clock_Mode"] == 1 and signals["Step_Overruns"] == 2
    assert signals["Jitter_P99"] == pytest.approx(0.4, abs=0.02)
    assert codec.decode(status[1]).signals["Cmd_Accepted"] == 1


def test_ticks_wrap(core, codec):
    modulus = signal_modulus(codec, "TCU_Pressure", "Step_Tick")
    assert modulus == 65536
    cmd = core.receive(command(codec), 0.0)
    assert codec.decode(core.step(cmd, step_tick=modulus + 3).frames[0]).signals["Step_Tick"] == 3


def test_jitter_quantiles():
    stats = JitterStats(0.01)
    for k in range(1000):
        stats.add(1e-4 if k < 990 else 5e-3)
    summary = stats.summary()
    assert summary.p50_ms == pytest.approx(0.11, abs=0.011)
    assert summary.p99_ms == pytest.approx(0.11, abs=0.011)
    assert summary.max_ms == pytest.approx(5.0)
    assert summary.overruns == 0
    stats.add(0.02)
    assert stats.summary().overruns == 1
    assert stats.recent_p99_s() == pytest.approx(5e-3)


def test_schedule_deadlines_are_absolute():
    schedule = DeadlineSchedule(0.01, start=100.0)
    assert [schedule.deadline(k) for k in (0, 1, 250)] == pytest.approx([100.0, 100.01, 102.5])


def test_schedule_skips_ahead_when_far_behind():
    import time

    schedule = DeadlineSchedule(
        0.01, max_catch_up=5, start=time.monotonic() - 1.0
    )  # 100 periods behind
    lateness, skipped = schedule.wait()
    assert skipped >= 99
    assert 0 <= lateness < 0.01 + 1e-9
    assert schedule.index == skipped + 1
