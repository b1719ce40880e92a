"""The precomputed codec against cantools: same bytes, same signals, same rejections.

The oracle packs with ``cantools`` (``Message.encode``/``decode``) and protects
with :func:`cantools.autosar.compute_profile2_crc`, reading limits, initial
values and the ``Overflow`` attribute straight from the cantools signals, as the
codec did before it precomputed its layouts.
"""

from __future__ import annotations

import math

import can
import cantools
import numpy as np
import pytest
from cantools.autosar import compute_profile2_crc
from hypothesis import given, settings
from hypothesis import strategies as st

import rig
from rig.codec import Codec
from rig.codec.codec import crc8_profile2
from rig.errors import E2EError

CODEC = Codec()
DB = cantools.database.load_file(str(rig.DBC_PATH), strict=True)
NAMES = tuple(m.name for m in DB.messages)


class Rejected(Exception):
    """The oracle refuses the value (cantools raises, or a limit of the DBC is violated)."""


def _field(signal) -> tuple[float, float]:
    lo, hi = (
        (-(1 << signal.length - 1), (1 << signal.length - 1) - 1)
        if signal.is_signed
        else (0, (1 << signal.length) - 1)
    )
    return tuple(sorted((lo * signal.scale + signal.offset, hi * signal.scale + signal.offset)))


def _limits(signal) -> tuple[float, float]:
    field = _field(signal)
    return (
        field[0] if signal.minimum is None else signal.minimum,
        field[1] if signal.maximum is None else signal.maximum,
    )


def _policy(signal) -> str:
    overflow = signal.dbc.attributes.get("Overflow")
    return overflow.definition.choices[overflow.value] if overflow is not None else "None"


def _default(signal):
    lo, hi = _limits(signal)
    if isinstance(signal.initial, (int, float)):
        return signal.initial
    return 0 if lo <= 0 <= hi else lo


def _data_id(message, counter: int) -> int:
    return int(message.dbc.attributes["E2E_DataIDList"].value.split(",")[counter], 0)


def oracle_encode(name: str, signals: dict, counter: int, check_range: bool) -> bytes:
    message = DB.get_message_by_name(name)
    values = {s.name: _default(s) for s in message.signals}
    values.update(signals)
    e2e = (f"{name}_CRC", f"{name}_Counter")
    for signal in message.signals:
        if signal.name in e2e:
            continue
        value, half = values[signal.name], abs(signal.scale) / 2
        lo, hi = _limits(signal)
        policy = _policy(signal)
        try:
            if policy == "Wrap":
                value = (round(value / signal.scale) % (1 << signal.length)) * signal.scale
            elif policy == "Saturate":
                value = min(max(value, lo), hi)
        except (ValueError, OverflowError) as exc:  # NaN, infinity
            raise Rejected(exc) from None
        if policy == "None" and check_range:
            lo, hi = lo - half, hi + half
        else:
            lo, hi = _field(signal)
            lo, hi = lo - half, hi + half
        if not lo <= value <= hi:
            raise Rejected(signal.name)
        values[signal.name] = value
    values[e2e[1]] = counter
    try:
        payload = bytearray(message.encode(values, strict=False))
    except Exception as exc:  # bitstruct refuses a raw value that does not fit its field
        raise Rejected(exc) from None
    payload[0] = compute_profile2_crc(payload, _data_id(message, counter))
    return bytes(payload)


def oracle_decode(frame_id: int, data: bytes) -> tuple[str, dict]:
    """``(name, signals)`` or ``Rejected`` with the reason as its message."""
    try:
        message = DB.get_message_by_frame_id(frame_id)
    except KeyError:
        raise Rejected("unknown") from None
    if len(data) != 8:
        raise Rejected("dlc")
    if compute_profile2_crc(data, _data_id(message, data[1] & 0x0F)) != data[0]:
        raise Rejected("crc")
    signals = message.decode(data, decode_choices=False)
    for signal in message.signals:
        if signal.name.endswith(("_CRC", "_Counter")) or _policy(signal) != "None":
            continue
        lo, hi = _limits(signal)
        half = abs(signal.scale) / 2
        if not lo - half <= signals[signal.name] <= hi + half:
            raise Rejected("range")
    del signals[f"{message.name}_CRC"], signals[f"{message.name}_Counter"]
    return message.name, signals


def value_strategy(signal) -> st.SearchStrategy:
    lo, hi = _field(signal)
    span = hi - lo
    grid = st.integers(-2, (1 << signal.length) + 1).map(lambda r: r * signal.scale + lo)
    return st.one_of(
        grid,
        st.floats(lo - 0.1 * span - 1, hi + 0.1 * span + 1),
        st.integers(int(lo) - 3, int(hi) + 3),
        st.sampled_from([math.nan, math.inf, -math.inf, lo, hi, (lo + hi) / 2]),
    )


@st.composite
def encodings(draw):
    name = draw(st.sampled_from(NAMES))
    message = DB.get_message_by_name(name)
    payload = [s for s in message.signals if not s.name.endswith(("_CRC", "_Counter"))]
    chosen = draw(st.lists(st.sampled_from(payload), unique_by=lambda s: s.name))
    signals = {s.name: draw(value_strategy(s)) for s in chosen}
    return name, signals, draw(st.integers(0, 15)), draw(st.booleans())


@settings(max_examples=3000, deadline=None)
@given(encodings())
def test_encode_equals_cantools(case):
    name, signals, counter, check_range = case
    try:
        expected = oracle_encode(name, signals, counter, check_range)
    except Rejected:
        with pytest.raises(E2EError) as info:
            CODEC.encode(name, signals, counter=counter, check_range=check_range)
        assert info.value.reason == "range"
        return
    msg = CODEC.encode(name, signals, counter=counter, check_range=check_range)
    assert bytes(msg.data) == expected
    assert msg.arbitration_id == DB.get_message_by_name(name).frame_id
    assert not msg.is_extended_id and msg.dlc == 8


@settings(max_examples=3000, deadline=None)
@given(
    st.sampled_from([m.frame_id for m in DB.messages] + [0x123]),
    st.binary(min_size=0, max_size=9),
    st.booleans(),
)
def test_decode_equals_cantools(frame_id, data, fix_crc):
    if fix_crc and len(data) == 8 and frame_id != 0x123:
        message = DB.get_message_by_frame_id(frame_id)
        data = bytes([compute_profile2_crc(data, _data_id(message, data[1] & 0x0F))]) + data[1:]
    msg = can.Message(arbitration_id=frame_id, data=data, is_extended_id=False)
    try:
        name, signals = oracle_decode(frame_id, data)
    except Rejected as exc:
        with pytest.raises(E2EError) as info:
            CODEC.decode(msg)
        assert info.value.reason == str(exc)
        return
    frame = CODEC.decode(msg)
    assert frame.name == name and frame.counter == data[1] & 0x0F
    assert frame.signals == signals
    assert [type(v) for v in frame.signals.values()] == [type(v) for v in signals.values()]
    assert list(frame.signals) == list(signals)


@given(st.binary(min_size=8, max_size=8), st.integers(0, 255))
def test_table_crc_equals_cantools_autosar(data, data_id):
    assert crc8_profile2(data, data_id) == compute_profile2_crc(data, data_id)


@st.composite
def templates(draw):
    """A message, its fixed signals, one to three varying signals (one as a bare name, as
    the single-signal template is made) with a value each, and a counter."""
    name = draw(st.sampled_from(NAMES))
    message = DB.get_message_by_name(name)
    payload = [s for s in message.signals if not s.name.endswith(("_CRC", "_Counter"))]
    varying = draw(
        st.lists(
            st.sampled_from(payload),
            min_size=1,
            max_size=min(3, len(payload)),
            unique_by=lambda s: s.name,
        )
    )
    names = {s.name for s in varying}
    others = [s for s in payload if s.name not in names]
    chosen = draw(st.lists(st.sampled_from(others), unique_by=lambda s: s.name)) if others else []
    fixed = {s.name: draw(value_strategy(s)) for s in chosen}
    values = []
    for signal in varying:
        lo, hi = _field(signal)
        low, high = _limits(signal)  # the fast float path's bounds, with half a step
        half = signal.scale / 2
        raw_mid = round(((low + high) / 2 - signal.offset) / signal.scale)
        edges = st.sampled_from(
            [
                *(int(lo), int(hi), int(lo) - 1, int(hi) + 1, 0, 1, True, False),
                *(float(lo), float(hi), low - half, low + half, high - half, high + half, -0.0),
                (raw_mid + 0.5) * signal.scale + signal.offset,  # rounds half to even
            ]
        )
        values.append(draw(st.one_of(value_strategy(signal), edges)))
    spec = (
        varying[0].name
        if len(varying) == 1 and draw(st.booleans())
        else tuple(s.name for s in varying)
    )
    return name, fixed, spec, tuple(values), draw(st.integers(0, 15))


@settings(max_examples=3000, deadline=None)
@given(templates())
def test_template_frames_equal_cantools_and_encode(case):
    """A FrameTemplate's frame is the frame cantools (and the codec's encode) makes of the
    same signals, for any values of the varying signals, edges and rejections included."""
    name, fixed, varying, values, counter = case
    names = (varying,) if isinstance(varying, str) else varying
    signals = {**fixed, **dict(zip(names, values, strict=True))}
    try:
        template = CODEC.template(name, fixed, varying)
    except E2EError as exc:
        assert exc.reason == "range"
        with pytest.raises(Rejected):
            oracle_encode(name, fixed, counter, True)
        return
    try:
        expected = oracle_encode(name, signals, counter, True)
    except Rejected:
        with pytest.raises(E2EError) as info:
            template.encode(*values, counter=counter)
        assert info.value.reason == "range"
        return
    msg = template.encode(*values, counter=counter)
    assert bytes(msg.data) == expected
    assert bytes(msg.data) == bytes(CODEC.encode(name, signals, counter=counter).data)
    assert msg.arbitration_id == DB.get_message_by_name(name).frame_id
    assert not msg.is_extended_id and msg.dlc == 8


@pytest.mark.parametrize(
    ("name", "varying", "values"),
    [
        ("OBS_Fault", ("Fault_Confidence", "Time_Since_Onset", "Step_Tick"), (73.6, 1.23, 7)),
        ("OBS_Fault", ("Step_Tick",), (65535,)),
        ("HIL_DutyCmd", ("PCSV_Duty", "SOL_Duty"), (12.34, 100.0)),
        ("OBS_Pressure", ("P_Eff_Pred", "Residual"), (-0.5, 0.25)),
    ],
)
@pytest.mark.parametrize("kind", [np.float64, np.float32, np.int64])
def test_template_numpy_scalars_equal_encode(name, varying, values, kind):
    """Numpy scalars take the codec's own packing and give Codec.encode's frame (cantools,
    the other tests' oracle, refuses some of them)."""
    scalars = tuple(kind(v) for v in values)
    template, codec = Codec().template(name, {}, varying), Codec()
    try:
        expected = bytes(codec.encode(name, dict(zip(varying, scalars, strict=True))).data)
    except E2EError as exc:
        with pytest.raises(E2EError) as info:
            template.encode(*scalars)
        assert info.value.reason == exc.reason
        return
    assert bytes(template.encode(*scalars).data) == expected


def test_template_every_tick_equals_encode():
    """Every Step_Tick of the no-fault OBS_Fault, over its whole counter sequence."""
    from rig.observer.core import NO_FAULT

    template, codec = Codec().template("OBS_Fault", NO_FAULT, "Step_Tick"), Codec()
    for tick in range(1 << 16):
        expected = codec.encode("OBS_Fault", {**NO_FAULT, "Step_Tick": tick})
        assert bytes(template.encode(tick).data) == bytes(expected.data), tick


def test_template_shares_the_message_counter_sequence():
    codec = Codec()
    template = codec.template("OBS_Fault", {"Fault_Class": 2}, "Step_Tick")
    counters = []
    for k in range(40):
        msg = template.encode(k) if k % 3 else codec.encode("OBS_Fault", {"Step_Tick": k})
        counters.append(msg.data[1] & 0x0F)
    assert counters == [k % 16 for k in range(40)]
    assert template.encode(5, counter=9).data[1] & 0x0F == 9
    assert codec.encode("OBS_Fault", {}).data[1] & 0x0F == 40 % 16  # explicit counter: untouched
    with pytest.raises(E2EError, match="counter 16"):
        template.encode(5, counter=16)


def test_template_refuses_unknown_overlapping_and_bad_signals():
    with pytest.raises(KeyError, match="Nope"):
        CODEC.template("OBS_Fault", {"Nope": 1}, "Step_Tick")
    with pytest.raises(KeyError, match="OBS_Fault_Counter"):
        CODEC.template("OBS_Fault", {}, "OBS_Fault_Counter")
    with pytest.raises(ValueError, match="both fixed and varying"):
        CODEC.template("OBS_Fault", {"Step_Tick": 1}, "Step_Tick")
    with pytest.raises(ValueError, match="named twice"):
        CODEC.template("OBS_Fault", {}, ("Step_Tick", "Step_Tick"))
    # with two bad values, the error is the one Codec.encode raises: the matrix's order
    with pytest.raises(E2EError, match="Fault_Confidence 1000"):
        CODEC.template("OBS_Fault", {}, ("Step_Tick", "Fault_Confidence")).encode("x", 1000.0)
    with pytest.raises(E2EError, match="Fault_Detected -2"):
        CODEC.template("OBS_Fault", {}, ("Fault_Class", "Fault_Detected")).encode(39, -2)
    with pytest.raises(TypeError, match="2 varying value"):
        CODEC.template("OBS_Fault", {}, ("Step_Tick", "Fault_Confidence")).encode(5)
    with pytest.raises(E2EError, match="Fault_Class 9"):
        CODEC.template("OBS_Fault", {"Fault_Class": 9}, "Step_Tick")
    template = CODEC.template("HIL_DutyCmd", {"SOL_Duty": 50.0}, "PCSV_Duty")
    with pytest.raises(E2EError, match="PCSV_Duty 101"):
        template.encode(101)
    with pytest.raises(E2EError, match="PCSV_Duty nan"):
        template.encode(math.nan)
