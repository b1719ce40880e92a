"""The experiment sender against an in-process TCU on python-can's virtual bus (no processes)."""

from __future__ import annotations

import uuid

import can
import numpy as np
import pytest

from rig.errors import BusError, ExperimentError
from rig.excite import Exciter
from rig.excite.inprocess import lockstep_tcu
from rig.profiles import build_profile


class RecordingPlant:
    """Test double: records the duties of every step."""

    def __init__(self) -> None:
        self.applied: list[tuple[float, float]] = []

    def step(self, pcsv: float, sol: float) -> tuple[float, float]:
        self.applied.append((pcsv, sol))
        return 5.0, 1.0

    def reset(self, pcsv: float, sol: float) -> None:
        self.applied.clear()


class DroppingBus(can.BusABC):
    """Wraps a bus and silently drops the n-th frame sent (a lost frame on the wire)."""

    def __init__(self, inner: can.BusABC, drop: int) -> None:
        self.inner, self.drop, self.sent = inner, drop, 0
        super().__init__(channel=inner.channel_info)

    def send(self, msg, timeout=None):
        self.sent += 1
        if self.sent != self.drop:
            self.inner.send(msg, timeout)

    def _recv_internal(self, timeout):
        return self.inner.recv(timeout), False

    def shutdown(self):
        self.inner.shutdown()
        super().shutdown()


@pytest.fixture
def tcu():
    """A lockstep TCU runner in a thread on a private virtual channel."""
    with lockstep_tcu(RecordingPlant(), "excite") as answering:
        yield answering


@pytest.mark.parametrize("window", [1, 5, 32])
def test_lockstep_every_step_answered_in_order(tcu, window):
    channel, runner = tcu
    profile = build_profile("multisine", duration=2.0, seed=1, n_sines=5, sol_range=(20, 100))
    with can.Bus(interface="virtual", channel=channel) as bus:
        result = Exciter(bus).run(profile, clock="lockstep", window=window, progress=False)
    assert (result.steps, result.answers, result.bad_answers) == (200, 200, 0)
    applied = np.array(runner.core.plant.applied)
    np.testing.assert_allclose(applied[:, 0], profile.pcsv_duty, atol=0.006)
    np.testing.assert_allclose(applied[:, 1], profile.sol_duty, atol=0.006)


def test_lockstep_names_the_lost_step(tcu):
    channel, _ = tcu
    profile = build_profile("const", duration=1.0)
    with (
        DroppingBus(can.Bus(interface="virtual", channel=channel), drop=6) as bus,
        pytest.raises(ExperimentError, match="answered step 6 but not step 5"),
    ):
        Exciter(bus).run(profile, clock="lockstep", window=4, progress=False)


def test_lockstep_timeout_without_tcu():
    with (
        can.Bus(interface="virtual", channel=f"nobody-{uuid.uuid4()}") as bus,
        pytest.raises(
            ExperimentError,
            match=r"no TCU_Pressure answer to step 0 within 0.2 s: is rig tcu "
            r"running with --clock lockstep\?",
        ),
    ):
        Exciter(bus).run(build_profile("const", duration=1.0), timeout_s=0.2, progress=False)


def test_realtime_sends_every_step_with_its_tick():
    channel = f"rt-{uuid.uuid4()}"
    with (
        can.Bus(interface="virtual", channel=channel) as listener,
        can.Bus(interface="virtual", channel=channel) as bus,
    ):
        exciter = Exciter(bus)
        result = exciter.run(build_profile("const", duration=0.2), clock="realtime", progress=False)
        ticks = []
        while (msg := listener.recv(0)) is not None:
            ticks.append(exciter.codec.decode(msg).signals["Cmd_Tick"])
    assert result.steps == 20 and result.send_jitter.steps == 20
    assert ticks == list(range(20))


class FailingBus(can.BusABC):
    """A bus whose every send fails, as a vanished adapter's does."""

    def __init__(self) -> None:
        super().__init__(channel="failing")

    def send(self, msg, timeout=None):
        raise can.CanOperationError("adapter gone")

    def _recv_internal(self, timeout):
        return None, False


def test_commands_carry_the_step_as_their_wrapping_tick_and_name_a_failed_send():
    from rig.codec import Codec
    from rig.excite.commands import Commands

    channel = f"cmd-{uuid.uuid4()}"
    with (
        can.Bus(interface="virtual", channel=channel) as listener,
        can.Bus(interface="virtual", channel=channel) as bus,
    ):
        commands = Commands(bus, Codec())
        for step in (0, 1, commands.modulus, commands.modulus + 2):
            commands.send(step, 12.5, 80)
        decoded = []
        while (msg := listener.recv(0)) is not None:
            decoded.append(Codec().decode(msg).signals)
    assert commands.modulus == 65536
    assert [s["Cmd_Tick"] for s in decoded] == [0, 1, 0, 2]
    assert {(s["PCSV_Duty"], s["SOL_Duty"]) for s in decoded} == {(12.5, 80.0)}
    with pytest.raises(BusError, match=r"bus lost while sending HIL_DutyCmd step 7: adapter gone"):
        Commands(FailingBus(), Codec()).send(7, 10.0, 0.0)


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_a_failed_send_stops_the_experiment_with_one_bus_error(clock):
    with pytest.raises(BusError, match=r"bus lost while sending HIL_DutyCmd step 0"):
        Exciter(FailingBus()).run(build_profile("const", duration=0.1), clock=clock, progress=False)


@pytest.mark.parametrize(
    "argv",
    [
        ["excite", "const"],
        ["campaign", "-o", "out"],
        ["control", "upshift"],
    ],
)
@pytest.mark.parametrize("option", [["--timeout", "nan"], ["--timeout", "0"], ["--window", "0"]])
def test_lockstep_options_are_checked_alike_by_every_command(
    isolated, monkeypatch, capsys, argv, option
):
    """One declaration and one check of --timeout/--window (a NaN timeout once passed campaign)."""
    from rig.cli import main

    monkeypatch.chdir(isolated)
    if argv[0] == "control" and option[0] == "--window":
        with pytest.raises(SystemExit):  # a closed loop has a window of one: no such option
            main([*argv, *option])
        assert "unrecognized arguments: --window" in capsys.readouterr().err
        return
    assert main([*argv, *option]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        f"rig {argv[0]}: error: {option[0]} {float(option[1]) if option[0] == '--timeout' else 0}: "
        + ("must be positive and finite" if option[0] == "--timeout" else "must be at least 1")
    ]
    assert not (isolated / "out").exists()
