"""Fault injection in the TCU: each kind changes the plant or the frames as docs/faults.md says,
and HIL_FaultCmd frames are checked, counted and scheduled."""

from __future__ import annotations

import can
import numpy as np
import pytest

from rig.cli import main
from rig.codec import Codec
from rig.errors import ConfigError, E2EError
from rig.faults import BY_NAME, KINDS, FaultClass, FaultSpec, parse_spec
from rig.plant import Plant, load_params
from rig.plant import kernel as plant_kernel
from rig.plant.model import derive
from rig.subparsers.fault import fault_command_signals
from rig.tcu import TcuConfig, TcuCore
from rig.vocab import COMMAND, FAULT_COMMAND, FAULT_STATUS, PRESSURE, STATUS_EVERY


class ConstantPlant:
    """Test double: a plant whose transducers read 2 bar line and 1.5 bar effective."""

    def step(self, pcsv: float, sol: float) -> tuple[float, float]:
        return 2.0, 1.5


@pytest.fixture(scope="module")
def codec() -> Codec:
    return Codec()


def make_core(plant=None, specs=()) -> TcuCore:
    core = TcuCore(plant or ConstantPlant(), TcuConfig(clock="lockstep"))
    for spec in specs:
        core.faults.schedule(spec)
    return core


def pressures(core: TcuCore, codec: Codec, steps: int) -> list[list[can.Message]]:
    """The ``TCU_Pressure`` frames sent at each of ``steps`` steps."""
    out = []
    for k in range(steps):
        frames = core.step(None, step_tick=k).frames
        out.append([f for f in frames if f.arbitration_id == codec.frame_id(PRESSURE)])
    return out


def test_spec_syntax_defaults_and_errors():
    spec = parse_spec("leak:onset=5,magnitude=2,ramp=1")
    assert (spec.kind, spec.onset, spec.value, spec.ramp, spec.duration) == ("leak", 5, 2, 1, 0)
    assert parse_spec("offset").value == BY_NAME["offset"].significant == 0.3
    assert parse_spec(str(spec)) == FaultSpec("leak", 5.0, 2.0, 1.0, 0.0)
    for bad in (
        "nosuch",
        "leak:onset",
        "leak:speed=3",
        "leak:onset=x",
        "leak:ramp=-1",
        "gain:magnitude=99",
        "leak:onset=inf",
    ):
        with pytest.raises(ConfigError, match="fault"):
            parse_spec(bad)
    assert len({k.code for k in KINDS}) == len(KINDS) and min(k.code for k in KINDS) == 1


def test_rig_tcu_refuses_a_bad_fault_spec_in_one_line(capsys):
    assert main(["tcu", "-i", "virtual", "-c", "x", "--fault", "leak:magnitude=-3"]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "magnitude=-3" in err[0]


@pytest.mark.parametrize("name", [k.name for k in KINDS if k.fault_class is FaultClass.ACTUATOR])
def test_physical_fault_scales_its_plant_parameter_after_onset_and_restores_it(name):
    params = load_params()
    plant = Plant(params, noise=False)
    kind = BY_NAME[name]
    core = make_core(plant, [FaultSpec(name, onset=0.05, duration=0.1)])
    healthy = derive(params, plant.oil_temp_c)
    faulty = derive(
        params.replace({kind.parameter: params[kind.parameter] * kind.significant}),
        plant.oil_temp_c,
    )
    changed = np.flatnonzero(healthy != faulty)
    assert changed.size >= 1
    seen = []
    for k in range(20):
        core.step(None)
        seen.append(np.array_equal(plant._prm, faulty))
        assert np.array_equal(plant._prm, faulty) or np.array_equal(plant._prm, healthy)
        assert bool(core.faults.active_mask) == (5 <= k < 15)
    assert seen == [5 <= k < 15 for k in range(20)]
    names = {plant_kernel.PARAM_NAMES[i] for i in changed}
    assert names  # the documented parameter reaches the kernel


def test_physical_fault_ramps_its_parameter():
    params = load_params()
    plant = Plant(params, noise=False)
    core = make_core(plant, [FaultSpec("leak", onset=0.0, magnitude=3.0, ramp=0.04)])
    index = plant_kernel.PARAM_NAMES.index("eng_leak")
    base = derive(params, plant.oil_temp_c)[index]
    ratios = []
    for _ in range(6):
        core.step(None)
        ratios.append(plant._prm[index] / base)
    assert ratios == pytest.approx([1.5, 2.0, 2.5, 3.0, 3.0, 3.0])


def test_open_sol_coil_lowers_the_clutch_pressure():
    def final(specs) -> float:
        core = make_core(Plant(noise=False), specs)
        command_duties = core.receive(
            Codec().encode(COMMAND, {"PCSV_Duty": 20.0, "SOL_Duty": 60.0, "Cmd_Tick": 0}), 0.0
        )
        p = 0.0
        for _ in range(150):
            p = core.step(command_duties).p_eff
        return p

    assert final([FaultSpec("sol_open")]) < final([]) - 0.5


@pytest.mark.parametrize(
    ("spec", "expected"),
    [
        (FaultSpec("offset", onset=0.02, magnitude=0.3), [1.5, 1.5, 1.8, 1.8]),
        (FaultSpec("gain", onset=0.02, magnitude=1.2), [1.5, 1.5, 1.8, 1.8]),
        (FaultSpec("drift", onset=0.02, magnitude=1.0), [1.5, 1.5, 1.51, 1.52]),
        (FaultSpec("dropout", onset=0.02), [1.5, 1.5, 0.0, 0.0]),
        (FaultSpec("offset", onset=0.0, magnitude=0.4, ramp=0.04), [1.6, 1.7, 1.8, 1.9]),
    ],
)
def test_sensor_fault_changes_the_sensed_effective_pressure_only(codec, spec, expected):
    core = make_core(specs=[spec])
    frames = pressures(core, codec, 4)
    signals = [codec.decode(f[0]).signals for f in frames]
    assert [s["P_Eff"] for s in signals] == pytest.approx(expected, abs=1e-3)
    assert all(s["P_Line"] == pytest.approx(2.0) for s in signals)


def test_stuck_holds_and_noise_scatters(codec):
    class Ramp:
        k = 0

        def step(self, pcsv, sol):
            self.k += 1
            return 2.0, 0.1 * self.k

    stuck = make_core(Ramp(), [FaultSpec("stuck", onset=0.02)])
    values = [codec.decode(f[0]).signals["P_Eff"] for f in pressures(stuck, codec, 5)]
    assert values == pytest.approx([0.1, 0.2, 0.3, 0.3, 0.3])
    noisy = make_core(specs=[FaultSpec("noise", magnitude=0.3, duration=0.5)])
    values = [codec.decode(f[0]).signals["P_Eff"] for f in pressures(noisy, codec, 100)]
    assert 0.2 < np.std(values[:50]) < 0.4 and np.std(values[50:]) == 0.0


def test_bus_faults_drop_corrupt_repeat_and_delay_pressure_frames(codec):
    dropped = pressures(make_core(specs=[FaultSpec("drop", onset=0.02, magnitude=1.0)]), codec, 4)
    assert [len(f) for f in dropped] == [1, 1, 0, 0]
    corrupt = pressures(make_core(specs=[FaultSpec("corrupt", magnitude=1.0)]), codec, 2)
    for frames in corrupt:
        with pytest.raises(E2EError) as exc:
            codec.decode(frames[0])
        assert exc.value.reason == "crc"
    repeated = pressures(make_core(specs=[FaultSpec("repeat", magnitude=1.0)]), codec, 2)
    assert [len(f) for f in repeated] == [2, 2]
    assert bytes(repeated[0][0].data) == bytes(repeated[0][1].data)
    delayed = pressures(
        make_core(specs=[FaultSpec("delay", magnitude=2.0, duration=0.05)]), codec, 8
    )
    ticks = [[codec.decode(f).signals["Step_Tick"] for f in frames] for frames in delayed]
    assert ticks == [[], [], [0], [1], [2], [3, 4, 5], [6], [7]]


def test_fault_command_schedules_and_bad_ones_are_rejected_and_counted(codec):
    core = make_core()
    good = codec.encode(FAULT_COMMAND, fault_command_signals("offset:onset=0.1,magnitude=0.5"))
    assert core.receive(good, 0.0) is None  # not a duty command
    bad_crc = codec.encode(FAULT_COMMAND, fault_command_signals("leak"))
    bad_crc.data[0] ^= 0x5A
    core.receive(bad_crc, 0.0)
    unknown = codec.encode(FAULT_COMMAND, {"Fault_Code": 42, "Fault_Magnitude": 1.0})
    core.receive(unknown, 0.0)
    out_of_limits = codec.encode(FAULT_COMMAND, {"Fault_Code": 10, "Fault_Magnitude": -2.0})
    core.receive(out_of_limits, 0.0)
    short = can.Message(
        arbitration_id=codec.frame_id(FAULT_COMMAND), data=good.data[:5], is_extended_id=False
    )
    core.receive(short, 0.0)
    stats = core.faults.stats
    assert (stats.accepted, stats.rej_crc, stats.rej_code, stats.rej_other) == (1, 1, 1, 2)
    assert core.stats.other_frames == 0 and core.stats.rejected == 0
    values = [codec.decode(f[0]).signals["P_Eff"] for f in pressures(core, codec, 12)]
    assert values == pytest.approx([1.5] * 10 + [2.0] * 2)  # onset 0.1 s after receipt
    for _ in range(STATUS_EVERY - 2):
        frames = core.step(None).frames
    status = codec.decode(frames[-1])
    assert status.name == FAULT_STATUS
    assert status.signals["Active_Faults"] == 1 << (BY_NAME["offset"].code - 1)
    assert (status.signals["Fault_Cmd_Accepted"], status.signals["Fault_Rej_CRC"]) == (1, 1)
    assert (status.signals["Fault_Rej_Code"], status.signals["Fault_Rej_Other"]) == (1, 2)
    record = core.faults.summary()["faults"][0]
    assert record["kind"] == "offset" and record["onset_step"] == 10 and record["onset_tick"] == 10
    assert record["source"] == "bus" and record["magnitude"] == 0.5
    core.receive(codec.encode(FAULT_COMMAND, fault_command_signals("clear")), 0.0)
    frames = core.step(None).frames
    assert codec.decode(frames[0]).signals["P_Eff"] == pytest.approx(1.5)
    assert core.faults.active_mask == 0 and core.faults.stats.accepted == 2
