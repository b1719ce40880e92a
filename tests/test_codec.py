"""The codec: round trips, AUTOSAR E2E profile 2 protection, counters, DLC, ranges, unknowns."""

from __future__ import annotations

import shutil

import can
import cantools
import pytest
from cantools.autosar import compute_profile2_crc
from hypothesis import given, settings
from hypothesis import strategies as st

import rig
from rig.codec import Codec, CounterCheck, Frame, Unwrapper
from rig.errors import ConfigError, E2EError

CODEC = Codec()
PLAIN = cantools.database.load_file(str(rig.DBC_PATH))

SAMPLES = {
    "HIL_DutyCmd": {"PCSV_Duty": 12.34, "SOL_Duty": 100.0, "Cmd_Tick": 65535},
    "HIL_FaultCmd": {
        "Fault_Code": 18,
        "Fault_Magnitude": -1.25,
        "Fault_Onset_Delay": 409.5,
        "Fault_Ramp": 0.5,
        "Fault_Duration": 51.1,
    },
    "TCU_FaultStatus": {
        "Active_Faults": 0x20001,
        "Fault_Cmd_Accepted": 255,
        "Fault_Rej_CRC": 1,
        "Fault_Rej_Code": 2,
        "Fault_Rej_Other": 15,
    },
    "OBS_Fault": {
        "Fault_Detected": 1,
        "Fault_Class": 2,
        "Fault_Confidence": 99.6,
        "Time_Since_Onset": 0.42,
        "Step_Tick": 777,
    },
    "TCU_Pressure": {
        "Cmd_Timeout": 1,
        "Failsafe_Active": 0,
        "Cmd_Rejected": 1,
        "P_Eff": -1.503,
        "P_Line": 7.661,
        "Step_Tick": 4242,
    },
    "TCU_Status": {
        "Clock_Mode": 1,
        "Sensor_Clamped": 1,
        "Plant_Time": 1234.56,
        "Oil_Temp": -20,
        "Jitter_P99": 0.42,
        "Step_Overruns": 3,
    },
    "TCU_CmdStats": {
        "Cmd_Accepted": 1048575,
        "Rej_CRC": 1,
        "Rej_Counter": 2,
        "Rej_DLC": 3,
        "Rej_Range": 255,
    },
    "OBS_Pressure": {
        "Pred_Valid": 1,
        "Sim_Valid": 0,
        "P_Eff_Pred": 7.4,
        "P_Eff_Sim": 32.767,
        "Residual": -32.768,
    },
    "OBS_Status": {
        "Frames_Processed": 60000,
        "Frames_Rejected": 7,
        "Gaps": 1,
        "Latency_P50": 0.12,
        "Latency_P99": 10.23,
    },
}


def data_id(name: str, counter: int) -> int:
    """The data ID for ``counter`` read straight from the DBC with plain cantools."""
    text = PLAIN.get_message_by_name(name).dbc.attributes["E2E_DataIDList"].value
    return int(text.split(",")[counter], 0)


def crc8_autosar(data: bytes) -> int:
    """CRC-8/AUTOSAR written out: polynomial 0x2F, init 0xFF, final XOR 0xFF."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x2F) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def test_every_message_is_sampled():
    assert set(SAMPLES) == set(CODEC.message_names)
    for name, signals in SAMPLES.items():
        assert set(signals) == set(CODEC.signal_names(name))


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_round_trip_every_message(name):
    msg = CODEC.encode(name, SAMPLES[name])
    assert msg.arbitration_id == CODEC.frame_id(name) and not msg.is_extended_id and msg.dlc == 8
    msg.timestamp = 12.5
    frame = CODEC.decode(msg)
    assert isinstance(frame, Frame) and frame.name == name and frame.timestamp == 12.5
    assert frame.frame_id == msg.arbitration_id and frame.counter == msg.data[1] & 0x0F
    assert frame.signals == pytest.approx(SAMPLES[name], abs=1e-9)


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_plain_cantools_decodes_and_the_crc_is_standard(name):
    codec = Codec()
    for counter in range(16):
        msg = codec.encode(name, SAMPLES[name])
        data = bytes(msg.data)
        decoded = PLAIN.decode_message(msg.arbitration_id, data, decode_choices=False)
        assert decoded[f"{name}_Counter"] == counter
        assert decoded[f"{name}_CRC"] == data[0]
        assert {k: v for k, v in decoded.items() if not k.startswith(name + "_")} == pytest.approx(
            SAMPLES[name], abs=1e-9
        )
        assert compute_profile2_crc(data, data_id(name, counter)) == data[0]
        assert crc8_autosar(data[1:] + bytes([data_id(name, counter)])) == data[0]


def test_independent_crc8_matches_the_autosar_check_value():
    assert crc8_autosar(b"123456789") == 0xDF  # AUTOSAR SWS CRC Library: CRC8H2F check value


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_crc_detects_every_single_bit_flip(name):
    codec = Codec()
    for _ in range(16):  # every counter value, hence every data ID
        data = bytes(codec.encode(name, SAMPLES[name]).data)
        for bit in range(64):
            flipped = bytearray(data)
            flipped[bit // 8] ^= 1 << (bit % 8)
            with pytest.raises(E2EError) as info:
                CODEC.decode(
                    can.Message(
                        arbitration_id=CODEC.frame_id(name), data=flipped, is_extended_id=False
                    )
                )
            assert info.value.reason == "crc", (name, bit)


@settings(max_examples=150, deadline=None)
@given(
    pcsv=st.integers(0, 10000),
    sol=st.integers(0, 10000),
    tick=st.integers(0, 65535),
    p_eff=st.integers(-32768, 32767),
    p_line=st.integers(-32768, 32767),
    bits=st.integers(0, 7),
)
def test_round_trip_is_exact_on_the_resolution_grid(pcsv, sol, tick, p_eff, p_line, bits):
    duty = CODEC.decode(
        CODEC.encode(
            "HIL_DutyCmd", {"PCSV_Duty": pcsv * 0.01, "SOL_Duty": sol * 0.01, "Cmd_Tick": tick}
        )
    )
    assert duty.signals == {"PCSV_Duty": pcsv * 0.01, "SOL_Duty": sol * 0.01, "Cmd_Tick": tick}
    status = {
        "Cmd_Timeout": bits & 1,
        "Failsafe_Active": bits >> 1 & 1,
        "Cmd_Rejected": bits >> 2 & 1,
    }
    pressure = CODEC.decode(
        CODEC.encode(
            "TCU_Pressure",
            {**status, "P_Eff": p_eff * 0.001, "P_Line": p_line * 0.001, "Step_Tick": tick},
        )
    )
    assert pressure.signals == pytest.approx(
        {**status, "P_Eff": p_eff * 0.001, "P_Line": p_line * 0.001, "Step_Tick": tick}, abs=1e-12
    )


def test_counter_sequence_wraps_and_is_per_message():
    codec = Codec()
    counters = [
        codec.encode("HIL_DutyCmd", SAMPLES["HIL_DutyCmd"]).data[1] & 0x0F for _ in range(34)
    ]
    assert counters == [i % 16 for i in range(34)]
    assert codec.decode(codec.encode("TCU_Pressure", SAMPLES["TCU_Pressure"])).counter == 0
    explicit = codec.decode(codec.encode("HIL_DutyCmd", SAMPLES["HIL_DutyCmd"], counter=9))
    assert explicit.counter == 9
    assert codec.decode(codec.encode("HIL_DutyCmd", SAMPLES["HIL_DutyCmd"])).counter == 34 % 16
    with pytest.raises(E2EError, match=r"counter 16 outside 0\.\.15"):
        codec.encode("HIL_DutyCmd", SAMPLES["HIL_DutyCmd"], counter=16)


def test_counter_check_ok_repeated_skipped_and_wrap():
    codec, check = Codec(), CounterCheck()
    frames = [
        codec.decode(codec.encode("TCU_Pressure", SAMPLES["TCU_Pressure"])) for _ in range(40)
    ]
    assert [check.check(f) for f in frames[:20]] == ["ok"] * 20  # first frame ok, 15 -> 0 wraps
    assert check.check(frames[19]) == "repeated" and check.last_skipped == 0
    assert check.check(frames[23]) == "skipped" and check.last_skipped == 3
    assert check.check(frames[24]) == "ok" and check.last_skipped == 0
    assert check.check(frames[24 + 15]) == "skipped" and check.last_skipped == 14
    assert check.lost == 17
    assert check.counts == {"ok": 21, "repeated": 1, "skipped": 2, "jumped": 0}
    other = codec.decode(codec.encode("HIL_DutyCmd", SAMPLES["HIL_DutyCmd"], counter=7))
    assert check.check(other) == "ok"  # each message has its own reference
    check.reset("TCU_Pressure")
    assert check.check(frames[5]) == "ok"
    check.reset()
    assert check.check_counter("HIL_DutyCmd", 0) == "ok"


def test_counter_check_rejects_jumps_beyond_max_delta_and_keeps_its_reference():
    """AUTOSAR profile 2 MaxDeltaCounter: a jump beyond it is no new data (issue 16.8)."""
    assert CODEC.max_delta_counter("HIL_DutyCmd") == 5  # E2E_MaxDeltaCounter in the DBC
    assert CODEC.max_delta_counter("TCU_Pressure") == 15  # the attribute's default
    check = CounterCheck(max_delta=5)
    assert [check.check_counter("cmd", c) for c in (0, 1, 2, 3)] == ["ok"] * 4
    assert check.check_counter("cmd", 1) == "jumped"  # 3 -> 1: a step of 14
    assert check.check_counter("cmd", 4) == "ok"  # still checked against 3
    assert check.check_counter("cmd", 9) == "skipped" and check.last_skipped == 4
    assert check.check_counter("cmd", 15) == "jumped"  # a step of 6
    assert check.counts == {"ok": 5, "repeated": 0, "skipped": 1, "jumped": 2}


@pytest.mark.parametrize(
    "data, dlc, remote", [(bytes(7), 7, False), (b"", 0, False), (None, 8, True)]
)
def test_wrong_dlc(data, dlc, remote):
    if data is None:
        msg = can.Message(arbitration_id=0x200, is_extended_id=False, is_remote_frame=True, dlc=8)
    else:
        msg = can.Message(arbitration_id=0x200, data=data, dlc=dlc, is_extended_id=False)
    with pytest.raises(E2EError, match=r"TCU_Pressure: DLC") as info:
        CODEC.decode(msg)
    assert info.value.reason == "dlc"


@pytest.mark.parametrize("field", ["PCSV_Duty", "SOL_Duty"])
def test_out_of_range_duty(field):
    with pytest.raises(E2EError, match=rf"HIL_DutyCmd: {field} 100.01 % outside 0..100") as info:
        CODEC.encode("HIL_DutyCmd", {**SAMPLES["HIL_DutyCmd"], field: 100.01})
    assert info.value.reason == "range"
    with pytest.raises(E2EError, match="outside"):
        CODEC.encode("HIL_DutyCmd", {**SAMPLES["HIL_DutyCmd"], field: float("nan")})
    # a bad frame built on purpose has a valid CRC and is caught on decode
    bad = CODEC.encode("HIL_DutyCmd", {**SAMPLES["HIL_DutyCmd"], field: 150.0}, check_range=False)
    assert (
        compute_profile2_crc(bytes(bad.data), data_id("HIL_DutyCmd", bad.data[1] & 15))
        == bad.data[0]
    )
    with pytest.raises(E2EError, match=rf"{field} 150 % outside 0..100") as info:
        CODEC.decode(bad)
    assert info.value.reason == "range"
    with pytest.raises(E2EError, match="does not fit the 16-bit field"):
        CODEC.encode("HIL_DutyCmd", {**SAMPLES["HIL_DutyCmd"], field: -1.0}, check_range=False)


def test_range_limits_are_inclusive():
    frame = CODEC.decode(CODEC.encode("HIL_DutyCmd", {"PCSV_Duty": 0.0, "SOL_Duty": 100.0}))
    assert frame.signals["PCSV_Duty"] == 0.0 and frame.signals["SOL_Duty"] == 100.0
    with pytest.raises(E2EError, match=r"P_Eff 40 bar outside -32\.768\.\.32\.767"):
        CODEC.encode("TCU_Pressure", {"P_Eff": 40.0})


def test_unknown_frames_and_names():
    for msg in (
        can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False),
        can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=True),
    ):
        with pytest.raises(E2EError, match="is not in the CAN matrix") as info:
            CODEC.decode(msg)
        assert info.value.reason == "unknown"
    with pytest.raises(E2EError, match="no message 'Nope'") as info:
        CODEC.encode("Nope", {})
    assert info.value.reason == "unknown"
    with pytest.raises(KeyError, match="no signal"):
        CODEC.encode("HIL_DutyCmd", {"PCSV_duty": 10.0})
    assert CODEC.message_name(0x200) == "TCU_Pressure" and CODEC.message_name(0x7FF) is None


def test_missing_signals_default_and_numpy_values_encode():
    import numpy as np

    frame = CODEC.decode(
        CODEC.encode("TCU_Pressure", {"P_Eff": np.float64(1.5), "Step_Tick": np.int64(7)})
    )
    assert frame.signals == {
        "Cmd_Timeout": 0,
        "Failsafe_Active": 0,
        "Cmd_Rejected": 0,
        "P_Eff": 1.5,
        "P_Line": 0.0,
        "Step_Tick": 7,
    }


def test_wrapping_and_saturating_signals():
    tick = CODEC.decode(CODEC.encode("TCU_Pressure", {"Step_Tick": 65536 + 5}))
    assert tick.signals["Step_Tick"] == 5
    status = CODEC.decode(
        CODEC.encode(
            "TCU_Status", {"Plant_Time": 167772.16 + 1.5, "Jitter_P99": 9.0, "Step_Overruns": 300}
        )
    )
    assert status.signals["Plant_Time"] == pytest.approx(1.5)
    assert (
        status.signals["Jitter_P99"] == pytest.approx(5.1) and status.signals["Step_Overruns"] == 44
    )
    obs = CODEC.decode(
        CODEC.encode(
            "OBS_Status", {"Latency_P99": 25.0, "Latency_P50": -1.0, "Frames_Processed": 70000}
        )
    )
    assert obs.signals["Latency_P99"] == pytest.approx(10.23) and obs.signals["Latency_P50"] == 0.0
    assert obs.signals["Frames_Processed"] == 70000 - 65536
    stats = CODEC.decode(
        CODEC.encode("TCU_CmdStats", {"Cmd_Accepted": 2**20 + 2, "Rej_CRC": 256 + 9})
    )
    assert stats.signals["Cmd_Accepted"] == 2 and stats.signals["Rej_CRC"] == 9


def test_unwrapper():
    unwrap = Unwrapper(bits=16)
    assert [unwrap.unwrap(raw) for raw in (65534, 65535, 0, 1, 5)] == [
        65534,
        65535,
        65536,
        65537,
        65541,
    ]
    small = Unwrapper(bits=8)
    assert [small.unwrap(raw) for raw in (250, 10, 10)] == [250, 266, 266]


def test_error_messages_are_one_line():
    with pytest.raises(E2EError) as info:
        CODEC.decode(can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=False))
    assert (
        info.value.reason == "crc"
        and "\n" not in str(info.value)
        and "HIL_DutyCmd: CRC 0x00" in str(info.value)
    )


def test_frame_ids_and_data_ids():
    assert {name: CODEC.frame_id(name) for name in CODEC.message_names} == {
        "HIL_DutyCmd": 0x100,
        "HIL_FaultCmd": 0x101,
        "TCU_Pressure": 0x200,
        "OBS_Pressure": 0x210,
        "OBS_Fault": 0x211,
        "TCU_FaultStatus": 0x302,
        "TCU_Status": 0x300,
        "TCU_CmdStats": 0x301,
        "OBS_Status": 0x310,
    }
    assert CODEC.data_ids("HIL_DutyCmd") == tuple(range(0x10, 0x20))


def test_bad_dbc_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="cannot load CAN matrix"):
        Codec(tmp_path / "missing.dbc")
    broken = tmp_path / "broken.dbc"
    shutil.copy(rig.DBC_PATH, broken)
    text = broken.read_text()
    broken.write_text(
        "\n".join(
            line
            for line in text.splitlines()
            if not line.startswith('BA_ "E2E_DataIDList" BO_ 512')
        )
    )
    with pytest.raises(
        ConfigError, match="message TCU_Pressure: E2E_DataIDList must list 16 byte values"
    ):
        Codec(broken)


@settings(max_examples=300, deadline=None)
@given(
    frame_id=st.sampled_from([0x100, 0x200, 0x210, 0x300, 0x301, 0x310, 0x7FF, 0]),
    data=st.binary(min_size=0, max_size=8),
    extended=st.booleans(),
    remote=st.booleans(),
)
def test_decode_of_any_frame_returns_a_frame_or_raises_e2e_error(frame_id, data, extended, remote):
    msg = can.Message(
        arbitration_id=frame_id,
        data=None if remote else data,
        is_extended_id=extended,
        is_remote_frame=remote,
        dlc=len(data),
    )
    try:
        frame = CODEC.decode(msg)
    except E2EError as exc:
        assert exc.reason in {"unknown", "dlc", "crc", "range"}
    else:
        assert frame.frame_id == frame_id and len(data) == 8
