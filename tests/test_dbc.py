"""The CAN matrix: loads in cantools (strict) and canmatrix, and both read every signal alike."""

from __future__ import annotations

import math

import canmatrix.formats
import cantools
import pytest

import rig
from rig.codec import doc

REQUIRED = {
    "HIL_DutyCmd": (0x100, 10, {"PCSV_Duty", "SOL_Duty", "Cmd_Tick"}),
    # sent on event (rig fault): no cycle
    "HIL_FaultCmd": (
        0x101,
        None,
        {"Fault_Code", "Fault_Magnitude", "Fault_Onset_Delay", "Fault_Ramp", "Fault_Duration"},
    ),
    "TCU_FaultStatus": (
        0x302,
        100,
        {
            "Active_Faults",
            "Fault_Cmd_Accepted",
            "Fault_Rej_CRC",
            "Fault_Rej_Code",
            "Fault_Rej_Other",
        },
    ),
    "OBS_Fault": (
        0x211,
        10,
        {"Fault_Detected", "Fault_Class", "Fault_Confidence", "Time_Since_Onset", "Step_Tick"},
    ),
    "TCU_Pressure": (
        0x200,
        10,
        {"Cmd_Timeout", "Failsafe_Active", "Cmd_Rejected", "P_Eff", "P_Line", "Step_Tick"},
    ),
    "TCU_Status": (0x300, 100, {"Plant_Time", "Oil_Temp", "Jitter_P99", "Step_Overruns"}),
    "TCU_CmdStats": (
        0x301,
        100,
        {"Cmd_Accepted", "Rej_CRC", "Rej_Counter", "Rej_DLC", "Rej_Range"},
    ),
    "OBS_Pressure": (0x210, 10, {"Pred_Valid", "Sim_Valid", "P_Eff_Pred", "P_Eff_Sim", "Residual"}),
    "OBS_Status": (
        0x310,
        1000,
        {"Frames_Processed", "Frames_Rejected", "Gaps", "Latency_P50", "Latency_P99"},
    ),
}


@pytest.fixture(scope="module")
def cantools_db():
    return cantools.database.load_file(str(rig.DBC_PATH), strict=True)


@pytest.fixture(scope="module")
def canmatrix_db():
    return canmatrix.formats.loadp_flat(str(rig.DBC_PATH))


def test_bus_parameters(cantools_db, canmatrix_db):
    assert cantools_db.dbc.attributes["Baudrate"].value == 500000
    assert int(canmatrix_db.attributes["Baudrate"]) == 500000
    assert {node.name for node in cantools_db.nodes} == {"HIL_HOST", "TCU", "OBSERVER"}
    assert {ecu.name for ecu in canmatrix_db.ecus} == {"HIL_HOST", "TCU", "OBSERVER"}
    assert not canmatrix_db.load_errors


def test_required_messages_and_signals(cantools_db):
    assert {m.name for m in cantools_db.messages} == set(REQUIRED)
    for name, (frame_id, cycle, signals) in REQUIRED.items():
        message = cantools_db.get_message_by_name(name)
        assert message.frame_id == frame_id and message.frame_id < 0x800
        assert not message.is_extended_frame and not message.is_fd and message.length == 8
        assert message.cycle_time == cycle
        names = {s.name for s in message.signals}
        assert signals | {f"{name}_CRC", f"{name}_Counter"} <= names
        crc, counter = (
            message.get_signal_by_name(f"{name}_CRC"),
            message.get_signal_by_name(f"{name}_Counter"),
        )
        assert (crc.start, crc.length, counter.start, counter.length) == (0, 8, 8, 4)
        assert message.dbc.attributes["E2E_Profile"].value == "P02"


def test_key_resolutions(cantools_db):
    duty = cantools_db.get_message_by_name("HIL_DutyCmd").get_signal_by_name("PCSV_Duty")
    assert (duty.scale, duty.minimum, duty.maximum, duty.unit) == (0.01, 0, 100, "%")
    p_eff = cantools_db.get_message_by_name("TCU_Pressure").get_signal_by_name("P_Eff")
    assert p_eff.is_signed and p_eff.scale == 0.001 and p_eff.unit == "bar"
    status = cantools_db.get_message_by_name("TCU_Pressure")
    assert {
        s.start // 4
        for s in status.signals
        if s.name in ("Cmd_Timeout", "Failsafe_Active", "Cmd_Rejected")
    } == {3}
    latency = cantools_db.get_message_by_name("OBS_Status").get_signal_by_name("Latency_P99")
    assert latency.scale == 0.01 and latency.unit == "ms"


def test_data_ids_are_16_distinct_bytes_per_message_and_unique(cantools_db):
    seen = set()
    for message in cantools_db.messages:
        ids = [int(text, 0) for text in message.dbc.attributes["E2E_DataIDList"].value.split(",")]
        assert len(ids) == 16 and all(0 <= i <= 0xFF for i in ids)
        assert not seen & set(ids)
        seen |= set(ids)


def _same(a, b) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return math.isclose(float(a), float(b), rel_tol=1e-12, abs_tol=1e-12)


def test_cantools_and_canmatrix_agree_on_every_signal(cantools_db, canmatrix_db):
    assert len(canmatrix_db.frames) == len(cantools_db.messages)
    compared = 0
    for message in cantools_db.messages:
        frame = canmatrix_db.frame_by_name(message.name)
        assert frame.arbitration_id.id == message.frame_id
        assert frame.arbitration_id.extended is False
        assert frame.size == message.length == 8
        # cantools reads an explicit cycle time of 0 (an event message) as None
        assert int(frame.attributes["GenMsgCycleTime"]) == (message.cycle_time or 0)
        assert frame.attributes["E2E_DataIDList"] == message.dbc.attributes["E2E_DataIDList"].value
        assert frame.transmitters == message.senders
        assert {s.name for s in frame.signals} == {s.name for s in message.signals}
        for signal in message.signals:
            other = frame.signal_by_name(signal.name)
            assert other.get_startbit(bit_numbering=1, start_little=True) == signal.start, (
                signal.name
            )
            assert other.size == signal.length, signal.name
            assert other.is_little_endian == (signal.byte_order == "little_endian"), signal.name
            assert other.is_signed == signal.is_signed, signal.name
            assert _same(other.factor, signal.scale), signal.name
            assert _same(other.offset, signal.offset), signal.name
            assert _same(other.min, signal.minimum), signal.name
            assert _same(other.max, signal.maximum), signal.name
            assert other.unit == (signal.unit or ""), signal.name
            assert other.receivers == signal.receivers, signal.name
            assert other.comment == signal.comment, signal.name
            assert {int(k): v for k, v in other.values.items()} == dict(signal.choices or {}), (
                signal.name
            )
            overflow = signal.dbc.attributes.get("Overflow")
            expected = overflow.definition.choices[overflow.value] if overflow else None
            assert other.attributes.get("Overflow") == expected, signal.name
            compared += 1
    assert compared == sum(len(m.signals) for m in cantools_db.messages) >= 40


def test_can_matrix_doc_is_generated_from_the_dbc():
    assert doc.main(["--check"]) == 0, "docs/can_matrix.md is stale: run python -m rig.codec.doc"
