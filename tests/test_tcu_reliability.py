"""The TCU under stale commands, a saturating transducer and a supervisor (issues 15.3, 16.7-16.9).

Core cases run without a bus; one case runs ``rig tcu`` as a process on a private hub.
"""

from __future__ import annotations

import uuid

import can
import pytest

from rig.codec import Codec
from rig.errors import ExperimentError
from rig.excite import Exciter
from rig.plant import Plant, load_params
from rig.profiles import build_profile
from rig.tcu import TcuConfig, TcuCore
from rig.vocab import COMMAND, STATUS, Clock

PRESSURE_SPAN = 32.767  # P_Line / P_Eff signal maximum (bar)


class RecordingPlant:
    """Test double: records the duties of every step, returns fixed pressures."""

    def __init__(self, p_line: float = 5.0, p_eff: float = 1.0) -> None:
        self.applied: list[tuple[float, float]] = []
        self.pressures = (p_line, p_eff)

    def step(self, pcsv: float, sol: float) -> tuple[float, float]:
        self.applied.append((pcsv, sol))
        return self.pressures


def command(codec: Codec, tick: int, counter: int | None = None, pcsv: float = 20.0):
    return codec.encode(
        COMMAND, {"PCSV_Duty": pcsv, "SOL_Duty": 50.0, "Cmd_Tick": tick}, counter=counter
    )


def lockstep(core: TcuCore, msg: can.Message, now: float = 0.0) -> bool:
    """What the lockstep runner does with one frame: step on a valid command. Stepped?"""
    cmd = core.receive(msg, now)
    if cmd is not None:
        core.step(cmd, step_tick=cmd.tick)
    return cmd is not None


def test_a_replayed_earlier_command_is_not_stepped_again():
    """Ticks 0-3, then tick 1's frame again (counter jump 14): no extra plant step."""
    codec, sender = Codec(), Codec()
    core = TcuCore(RecordingPlant(), TcuConfig(clock=Clock.LOCKSTEP), codec)
    frames = [command(sender, tick) for tick in range(4)]
    assert all(lockstep(core, frame) for frame in frames)
    assert not lockstep(core, frames[1])
    assert len(core.plant.applied) == core.steps == 4
    assert (core.stats.jumped, core.stats.rej_counter, core.stats.rejected) == (1, 1, 1)
    assert lockstep(core, command(sender, 4))  # the sender's next frame is fine
    assert core.stats.skipped == 0


def test_an_answered_tick_is_never_stepped_again_even_with_a_fresh_counter():
    codec = Codec()
    core = TcuCore(RecordingPlant(), TcuConfig(clock=Clock.LOCKSTEP), codec)
    for tick in range(3):
        assert lockstep(core, command(codec, tick))
    assert not lockstep(core, command(codec, 2))  # counter 3 is in sequence, tick 2 answered
    assert not lockstep(core, command(codec, 0, counter=4))  # behind
    assert (core.stats.stale, core.stats.rej_counter, core.steps) == (2, 2, 3)
    assert "tick already answered 2" in str(core.stats)
    # ticks wrap: 65535 -> 0 is ahead
    wrap = TcuCore(RecordingPlant(), TcuConfig(clock=Clock.LOCKSTEP), codec)
    assert lockstep(wrap, command(codec, 65535)) and lockstep(wrap, command(codec, 0))


def test_a_counter_jump_beyond_max_delta_is_rejected_and_counted():
    codec = Codec()
    assert codec.max_delta_counter(COMMAND) == 5
    core = TcuCore(RecordingPlant(), TcuConfig(clock=Clock.LOCKSTEP), codec)
    assert lockstep(core, command(codec, 0, counter=0))
    assert not lockstep(core, command(codec, 6, counter=6))  # a step of 6
    assert lockstep(core, command(codec, 5, counter=5))  # a step of 5: 4 lost, applied
    assert (core.stats.jumped, core.stats.skipped, core.stats.rej_counter) == (1, 1, 2)
    assert core.steps == 2


def test_a_new_experiment_from_the_same_sender_starts_again_at_tick_0():
    codec = Codec()
    core = TcuCore(RecordingPlant(), TcuConfig(clock=Clock.LOCKSTEP), codec)
    first = [command(codec, tick) for tick in range(5)]
    assert all(lockstep(core, frame) for frame in first)
    assert lockstep(core, command(codec, 0))  # tick 0, counter 5: in sequence
    assert not lockstep(core, first[0])  # the first run's tick 0, counter 0: a jump
    assert core.steps == 6 and core.stats.rejected == 1


def test_a_restarted_sender_is_accepted_after_the_command_timeout():
    codec = Codec()
    core = TcuCore(RecordingPlant(), TcuConfig(clock=Clock.LOCKSTEP, timeout_s=0.05), codec)
    for tick in range(5):
        assert lockstep(core, command(codec, tick), now=0.001 * tick)
    restarted = Codec()
    assert not lockstep(core, command(restarted, 0), now=0.01)  # within the timeout: stale
    assert lockstep(core, command(restarted, 0), now=1.0)  # after it: a new experiment


def test_pressures_beyond_the_transducer_span_are_clamped_flagged_and_counted():
    codec = Codec()
    plant = RecordingPlant(p_line=44.292, p_eff=-40.0)
    core = TcuCore(plant, TcuConfig(clock=Clock.LOCKSTEP), codec)
    frames = core.step(None).frames
    answer = codec.decode(frames[0]).signals
    assert answer["P_Line"] == pytest.approx(PRESSURE_SPAN)
    assert answer["P_Eff"] == pytest.approx(-32.768)
    plant.pressures = (5.0, 1.0)
    frames = [f for _ in range(9) for f in core.step(None).frames]
    status = [codec.decode(f) for f in frames if codec.message_name(f.arbitration_id) == STATUS]
    assert status[0].signals["Sensor_Clamped"] == 1 and core.clamped_steps == 1
    frames = [f for _ in range(10) for f in core.step(None).frames]
    status = [codec.decode(f) for f in frames if codec.message_name(f.arbitration_id) == STATUS]
    assert status[0].signals["Sensor_Clamped"] == 0  # flagged once, for its own 100 ms


def test_a_valid_parameter_file_with_44_bar_keeps_the_tcu_running(tmp_path):
    """``[mpc] regulator_spring_preload_n = 300`` is in range and drives P_Line past 32.767 bar."""
    path = tmp_path / "stiff.toml"
    path.write_text("[mpc]\nregulator_spring_preload_n = 300\n")
    plant = Plant(load_params(path), seed=1)
    core = TcuCore(plant, TcuConfig(clock=Clock.REALTIME))
    results = [core.step(None) for _ in range(20)]
    assert core.steps == 20 and core.clamped_steps > 0
    assert max(r.p_line for r in results) == pytest.approx(PRESSURE_SPAN)


def test_the_exciter_names_another_sender_on_the_bus():
    channel = f"tcu-{uuid.uuid4()}"
    with (
        can.Bus(interface="virtual", channel=channel) as ours,
        can.Bus(interface="virtual", channel=channel) as theirs,
    ):
        theirs.send(command(Codec(), 0))
        profile = build_profile("multisine", duration=5.0)
        with pytest.raises(ExperimentError, match="another sender is on the bus"):
            Exciter(ours).run(profile, timeout_s=0.2, window=1, progress=False)


def test_rig_tcu_reports_ready_and_its_result_and_survives_a_44_bar_plant(tmp_path):
    from rig.bus import open_bus
    from rig.bus.hub_process import HubProcess
    from rig.campaign import Supervisor

    params = tmp_path / "stiff.toml"
    params.write_text("[mpc]\nregulator_spring_preload_n = 300\n")
    profile = build_profile("multisine", duration=5.0)
    with HubProcess() as hub, Supervisor(ready_timeout=120.0) as sup:
        bus_args = ["-i", "rig_hub", "-c", hub.channel]
        argv = ["tcu", *bus_args, "--clock", "lockstep", "--plant-params", str(params)]
        with open_bus(None, interface="rig_hub", channel=hub.channel) as bus:
            tcu = sup.start_rig("rig tcu", argv)
            ready = tcu.ready_event
            assert ready is not None and ready.fields["clock"] == "lockstep"
            assert ready.fields["bus"]
            exciter = Exciter(bus)
            exciter.wait_for_tcu(10.0)
            result = exciter.run(profile, window=8, progress=False)
        assert result.answers == len(profile.t)
        assert sup.stop(tcu) == 0
        fields = tcu.result()
    assert fields is not None
    assert fields["steps"] == len(profile.t) and fields["clamped_steps"] > 0
    assert fields["commands"]["accepted"] == len(profile.t)
    assert fields["summary"].startswith("commands accepted ")
    assert not any("Traceback" in line for line in tcu.output())
