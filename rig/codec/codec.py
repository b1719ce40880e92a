"""Encode, protect, check and decode every frame of the CAN matrix.

Each message carries AUTOSAR E2E profile 2 protection: a CRC-8/AUTOSAR in
byte 0 over bytes 1-7 and a data ID, and a 4-bit sequence counter in the low
nibble of byte 1 that also selects the data ID from the message's 16-entry
``E2E_DataIDList`` DBC attribute.

The cantools database is the source of truth: every signal's start bit, length,
signedness, scale, offset, limits, initial value and ``Overflow`` attribute, and
every message's data IDs, are read from it once, into a flat layout per
message. Frames are then packed and unpacked as one 64-bit little-endian
integer with shifts and masks, and the CRC is table-driven, which gives the same
bytes, signals and rejections as ``cantools`` plus
:func:`cantools.autosar.compute_profile2_crc` at a fraction of the cost (the
property tests in ``tests/test_codec_fast.py`` compare both).

Signals whose DBC attribute ``Overflow`` is ``Wrap`` are encoded modulo their
bit range, ``Saturate`` ones are clamped, all others are range-checked
against the DBC minimum and maximum on encode and on decode.

A message sent again and again with the same content but for a few signals (the observer's
``OBS_Fault``: its ``Step_Tick`` follows the steps, an alarm's confidence and age change) is
encoded cheaper from a :class:`FrameTemplate` (:meth:`Codec.template`): the other signals
are packed once, as an AUTOSAR COM I-PDU buffer holds them, and each frame only packs the
varying signals, the counter and the CRC; the frames are those :meth:`Codec.encode` makes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import cantools

import rig
from rig.errors import ConfigError, E2EError

DLC = 8
COUNTER_MODULUS = 16
#: CRC-8/AUTOSAR (E2E profile 2): polynomial 0x2F, initial value 0xFF, final XOR 0xFF.
CRC8_POLY, CRC8_INIT, CRC8_XOR = 0x2F, 0xFF, 0xFF

# how an encoded value is treated before packing
_CHECK, _WRAP, _SATURATE = 0, 1, 2
_INFINITIES = (float("inf"), float("-inf"))


def _crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


CRC8_TABLE = _crc8_table(CRC8_POLY)


def crc8_profile2(data: bytes | bytearray, data_id: int) -> int:
    """The E2E profile 2 CRC of an 8-byte frame: CRC-8/AUTOSAR over bytes 1-7, then ``data_id``."""
    t = CRC8_TABLE
    crc = t[CRC8_INIT ^ data[1]]
    crc = t[crc ^ data[2]]
    crc = t[crc ^ data[3]]
    crc = t[crc ^ data[4]]
    crc = t[crc ^ data[5]]
    crc = t[crc ^ data[6]]
    crc = t[crc ^ data[7]]
    return t[crc ^ data_id] ^ CRC8_XOR


@dataclass(slots=True)
class Frame:
    """A decoded, E2E-checked frame: payload signals (physical values), counter, bus timestamp."""

    name: str
    signals: dict[str, float | int]
    counter: int
    timestamp: float
    frame_id: int


@dataclass(frozen=True, slots=True)
class _Field:
    """One payload signal, resolved from cantools: where it sits, its scaling and its limits.

    ``lo``/``hi`` (with ``text``) are the range check of a ``_CHECK`` signal, or
    the clamp of a ``_SATURATE`` one; ``field_lo``/``field_hi`` what fits the bit
    field (``check_range=False``). Both absorb half a resolution step of float
    rounding. ``raw_lo``/``raw_hi`` bound the raw integer.
    """

    name: str
    default: float | int
    policy: int
    lo: float
    hi: float
    text: str
    field_lo: float
    field_hi: float
    field_text: str
    start: int
    mask: int
    sign_bit: int  # 0 for unsigned signals
    scale: float
    offset: float
    identity: bool  # scale 1, offset 0: the raw value is the physical one
    modulus: int
    raw_lo: int
    raw_hi: int


@dataclass(slots=True)
class _Spec:
    """Everything the codec needs about one message, resolved once."""

    name: str
    frame_id: int
    message: Any  # cantools Message
    data_ids: tuple[int, ...]
    max_delta_counter: int
    names: frozenset[str]  # every signal name encode accepts (payload, CRC, counter)
    payload: tuple[str, ...]
    fields: tuple[_Field, ...]
    checked: tuple[_Field, ...]  # range-checked on decode


def _pack(
    name: str, fields: tuple[_Field, ...], signals: dict[str, float | int], check_range: bool
) -> int:
    """``fields`` of message ``name`` packed from ``signals`` (physical values; a missing one
    takes its default) into the payload word; see :meth:`Codec.encode` for the checks."""
    word = 0
    get = signals.get
    for f in fields:
        value = get(f.name, f.default)
        policy = f.policy
        if policy == _CHECK and check_range:
            if not f.lo <= value <= f.hi:  # also catches NaN
                raise E2EError("range", f"{name}: {f.name} {value:g}{f.text}")
        else:
            if policy == _WRAP:
                if value != value or value in _INFINITIES:
                    raise E2EError("range", f"{name}: {f.name} {value:g}{f.field_text}")
                value = (round(value / f.scale) % f.modulus) * f.scale
            elif policy == _SATURATE:
                value = min(max(value, f.lo), f.hi)
            if not f.field_lo <= value <= f.field_hi:
                raise E2EError("range", f"{name}: {f.name} {value:g}{f.field_text}")
        if not isinstance(value, (int, float)):
            value = float(value)
        # cantools divides exactly when the scale divides the value; the quotient is then
        # the same integer, so one rounded division gives cantools' raw value
        raw = round(value) if f.identity else round((value - f.offset) / f.scale)
        if not f.raw_lo <= raw <= f.raw_hi:
            raise E2EError("range", f"{name}: {f.name} {value:g}{f.field_text}")
        word |= (raw & f.mask) << f.start
    return word


class Codec:
    """The rig's CAN matrix: ``encode(name, signals) -> can.Message``, ``decode(msg) -> Frame``.

    One instance keeps one E2E sequence counter per message for encoding;
    it is not thread-safe (use one per sending thread).
    """

    def __init__(self, dbc_path: str | Path = rig.DBC_PATH) -> None:
        self.dbc_path = Path(dbc_path)
        try:
            db = cantools.database.load_file(str(self.dbc_path), strict=True)
        except (OSError, cantools.database.UnsupportedDatabaseFormatError) as exc:
            raise ConfigError(f"{self.dbc_path}: cannot load CAN matrix: {exc}") from None
        if not isinstance(db, cantools.database.can.Database):
            raise ConfigError(f"{self.dbc_path}: not a CAN database")
        self.db = db
        self._by_name: dict[str, _Spec] = {}
        self._by_id: dict[int, _Spec] = {}
        for message in self.db.messages:
            spec = self._resolve(message)
            self._by_name[spec.name] = spec
            self._by_id[spec.frame_id] = spec
        self._next_counter = dict.fromkeys(self._by_name, 0)

    @property
    def message_names(self) -> tuple[str, ...]:
        """Names of all messages in the matrix."""
        return tuple(self._by_name)

    def frame_id(self, name: str) -> int:
        """The 11-bit identifier of message ``name``."""
        return self._spec(name).frame_id

    def message_name(self, frame_id: int) -> str | None:
        """The name of the message with identifier ``frame_id``, or ``None``."""
        spec = self._by_id.get(frame_id)
        return spec.name if spec else None

    def signal_names(self, name: str) -> tuple[str, ...]:
        """Payload signals of message ``name`` (without its CRC and counter)."""
        return self._spec(name).payload

    def data_ids(self, name: str) -> tuple[int, ...]:
        """The 16 E2E profile 2 data IDs of message ``name``, indexed by counter."""
        return self._spec(name).data_ids

    def max_delta_counter(self, name: str) -> int:
        """E2E profile 2 MaxDeltaCounter of message ``name``: the largest counter step accepted.

        From the message's ``E2E_MaxDeltaCounter`` DBC attribute; 15 (any step) without it.
        """
        return self._spec(name).max_delta_counter

    def encode(
        self,
        name: str,
        signals: dict[str, float | int],
        counter: int | None = None,
        check_range: bool = True,
    ) -> can.Message:
        """Pack ``signals`` (physical values) into message ``name`` with counter and CRC.

        Missing signals take their DBC initial value (0 unless set). Without
        ``counter`` the message's own sequence 0..15 is used and advanced; an
        explicit ``counter`` leaves that sequence alone. ``check_range=False``
        only requires values to fit their bit fields (to build bad frames on
        purpose). Raises :class:`E2EError` with reason ``range`` for a value
        outside its limits (NaN included), :class:`KeyError` for an unknown signal.
        """
        spec = self._by_name.get(name) or self._spec(name)
        if not spec.names.issuperset(signals):
            unknown = sorted(set(signals) - spec.names)
            raise KeyError(f"{name}: no signal(s) {', '.join(unknown)}")
        return self._protect(spec, _pack(name, spec.fields, signals, check_range), counter)

    def template(
        self, name: str, signals: dict[str, float | int], varying: str | tuple[str, ...]
    ) -> FrameTemplate:
        """A :class:`FrameTemplate` of message ``name``: ``signals`` packed once, the
        ``varying`` signal (or signals) given per frame."""
        return FrameTemplate(self, name, signals, varying)

    def _protect(self, spec: _Spec, word: int, counter: int | None) -> can.Message:
        """The frame of payload ``word`` with its E2E counter (``None``: the message's own
        sequence, advanced) and CRC."""
        name = spec.name
        if counter is None:
            counter = self._next_counter[name]
            self._next_counter[name] = (counter + 1) % COUNTER_MODULUS
        elif not 0 <= counter < COUNTER_MODULUS:
            raise E2EError("range", f"{name}: counter {counter} outside 0..15")
        payload = bytearray((word | counter << 8).to_bytes(DLC, "little"))
        payload[0] = crc8_profile2(payload, spec.data_ids[counter])
        return can.Message(arbitration_id=spec.frame_id, data=payload, is_extended_id=False)

    def decode(self, msg: can.Message) -> Frame:
        """Check and unpack a received frame.

        Raises :class:`E2EError` with reason ``unknown`` (identifier not in
        the matrix), ``dlc`` (not 8 data bytes), ``crc`` or ``range`` (a value
        outside its DBC minimum/maximum). Counter continuity is checked by
        :class:`CounterCheck`.
        """
        spec = self._by_id.get(msg.arbitration_id)
        if spec is None or msg.is_extended_id or msg.is_error_frame:
            kind = "extended " if msg.is_extended_id else ""
            raise E2EError(
                "unknown", f"frame {kind}0x{msg.arbitration_id:X} is not in the CAN matrix"
            )
        data = msg.data
        if len(data) != DLC or msg.dlc != DLC or msg.is_remote_frame:
            raise E2EError(
                "dlc", f"{spec.name}: DLC {msg.dlc} ({len(data)} data bytes), expected {DLC}"
            )
        counter = data[1] & 0x0F
        crc = crc8_profile2(data, spec.data_ids[counter])
        if crc != data[0]:
            raise E2EError(
                "crc", f"{spec.name}: CRC 0x{data[0]:02X}, expected 0x{crc:02X} (counter {counter})"
            )
        word = int.from_bytes(data, "little")
        signals: dict[str, float | int] = {}
        for f in spec.fields:
            raw = (word >> f.start) & f.mask
            if raw & f.sign_bit:
                raw -= f.mask + 1
            signals[f.name] = raw if f.identity else raw * f.scale + f.offset
        for f in spec.checked:
            value = signals[f.name]
            if not f.lo <= value <= f.hi:
                raise E2EError("range", f"{spec.name}: {f.name} {value:g}{f.text}")
        return Frame(spec.name, signals, counter, msg.timestamp, spec.frame_id)

    def message(self, name: str) -> Any:
        """The cantools message ``name`` (signal lengths, scales, choices)."""
        return self._spec(name).message

    def _spec(self, name: str) -> _Spec:
        try:
            return self._by_name[name]
        except KeyError:
            raise E2EError(
                "unknown", f"no message {name!r} in the CAN matrix {self.dbc_path.name}"
            ) from None

    def _resolve(self, message: Any) -> _Spec:
        where = f"{self.dbc_path}: message {message.name}"
        if message.length != DLC or message.is_extended_frame or message.is_fd:
            raise ConfigError(f"{where}: must be a classic 11-bit frame with DLC {DLC}")
        crc_signal, counter_signal = f"{message.name}_CRC", f"{message.name}_Counter"
        layout = {s.name: (s.start, s.length, s.byte_order) for s in message.signals}
        if layout.get(crc_signal) != (0, 8, "little_endian") or layout.get(counter_signal) != (
            8,
            4,
            "little_endian",
        ):
            raise ConfigError(
                f"{where}: needs {crc_signal} at bit 0 (8 bits) "
                f"and {counter_signal} at bit 8 (4 bits)"
            )
        attributes = message.dbc.attributes if message.dbc else {}
        profile = attributes.get("E2E_Profile")
        if profile is None or profile.value != "P02":
            raise ConfigError(f"{where}: E2E_Profile must be P02")
        try:
            data_ids = tuple(int(text, 0) for text in attributes["E2E_DataIDList"].value.split(","))
        except (KeyError, ValueError):
            data_ids = ()
        if len(data_ids) != COUNTER_MODULUS or not all(0 <= d <= 0xFF for d in data_ids):
            raise ConfigError(f"{where}: E2E_DataIDList must list 16 byte values")
        max_delta = attributes.get("E2E_MaxDeltaCounter")
        max_delta_counter = COUNTER_MODULUS - 1 if max_delta is None else max_delta.value
        if not isinstance(max_delta_counter, int) or not 1 <= max_delta_counter < COUNTER_MODULUS:
            raise ConfigError(f"{where}: E2E_MaxDeltaCounter must be within 1..15")
        fields = [
            self._resolve_signal(where, signal)
            for signal in message.signals
            if signal.name not in (crc_signal, counter_signal)
        ]
        return _Spec(
            name=message.name,
            frame_id=message.frame_id,
            message=message,
            data_ids=data_ids,
            max_delta_counter=max_delta_counter,
            names=frozenset(s.name for s in message.signals),
            payload=tuple(f.name for f in fields),
            fields=tuple(fields),
            checked=tuple(f for f in fields if f.policy == _CHECK),
        )

    @staticmethod
    def _resolve_signal(where: str, signal: Any) -> _Field:
        if signal.byte_order != "little_endian" or signal.is_float:
            raise ConfigError(
                f"{where}: signal {signal.name} must be an Intel (little-endian) integer signal"
            )
        if signal.multiplexer_ids or signal.is_multiplexer:
            raise ConfigError(f"{where}: signal {signal.name}: multiplexing is not supported")
        scale, offset = signal.conversion.scale, signal.conversion.offset
        raw_lo, raw_hi = (
            (-(1 << signal.length - 1), (1 << signal.length - 1) - 1)
            if signal.is_signed
            else (0, (1 << signal.length) - 1)
        )
        field_lo, field_hi = sorted((raw_lo * scale + offset, raw_hi * scale + offset))
        minimum = field_lo if signal.minimum is None else signal.minimum
        maximum = field_hi if signal.maximum is None else signal.maximum
        initial = signal.initial if isinstance(signal.initial, (int, float)) else None
        default = initial if initial is not None else (0 if minimum <= 0 <= maximum else minimum)
        overflow = signal.dbc.attributes.get("Overflow") if signal.dbc else None
        choice = overflow.definition.choices[overflow.value] if overflow is not None else "None"
        tolerance = abs(scale) / 2  # one half resolution step absorbs float rounding
        if choice == "Wrap":
            if offset != 0 or signal.is_signed:
                raise ConfigError(
                    f"{where}: wrapping signal {signal.name} must be unsigned without offset"
                )
            policy, lo, hi = _WRAP, minimum, maximum
        elif choice == "Saturate":
            policy, lo, hi = _SATURATE, minimum, maximum
        else:
            policy, lo, hi = _CHECK, minimum - tolerance, maximum + tolerance
        return _Field(
            name=signal.name,
            default=default,
            policy=policy,
            lo=lo,
            hi=hi,
            text=f"{' ' + signal.unit if signal.unit else ''} outside {minimum:g}..{maximum:g}",
            field_lo=field_lo - tolerance,
            field_hi=field_hi + tolerance,
            field_text=f" does not fit the {signal.length}-bit field",
            start=signal.start,
            mask=(1 << signal.length) - 1,
            sign_bit=1 << signal.length - 1 if signal.is_signed else 0,
            scale=scale,
            offset=offset,
            identity=scale == 1 and offset == 0,
            modulus=1 << signal.length,
            raw_lo=raw_lo,
            raw_hi=raw_hi,
        )


class FrameTemplate:
    """A message whose content mostly stays: its other signals packed once, the ``varying``
    ones (a tick; an alarm's confidence and age) packed per frame.

    As an AUTOSAR COM I-PDU buffer keeps the signals between transmissions and the E2E
    protection only writes counter and CRC into it, :meth:`encode` ORs the varying signals
    into the payload packed at construction and protects it. It gives the bytes
    ``codec.encode(name, {**signals, **dict(zip(varying, values))})`` gives, with the same
    checks and errors, and draws its counter from the codec's own sequence of the message, so
    frames of a template and of :meth:`Codec.encode` interleave as one sequence. Per field, an
    ``int`` that is its own raw value (an unscaled field, within its limits) is shifted in,
    and a ``float`` that needs no clamp (within the DBC limits and the bit field) is scaled
    and rounded as :meth:`Codec.encode` does. When any value is neither, all of them go
    through the codec's own packing in the matrix's signal order, so wrapping, saturation
    and the first error raised are :meth:`Codec.encode`'s.

    Raises :class:`KeyError` for a signal ``name`` does not carry in its payload,
    :class:`ValueError` for a varying signal among ``signals`` or named twice, and
    :class:`E2EError` for a fixed value out of its range; :meth:`encode` raises
    :class:`TypeError` for a number of values other than the varying signals'.
    """

    __slots__ = ("_base", "_codec", "_fast", "_fields", "_names", "_spec")

    def __init__(
        self,
        codec: Codec,
        name: str,
        signals: dict[str, float | int],
        varying: str | tuple[str, ...],
    ) -> None:
        spec = codec._spec(name)
        names = (varying,) if isinstance(varying, str) else tuple(varying)
        unknown = sorted((set(signals) | set(names)) - set(spec.payload))
        if unknown:
            raise KeyError(f"{name}: no payload signal(s) {', '.join(unknown)}")
        both = sorted(set(signals) & set(names))
        if both:
            raise ValueError(f"{name}: signal {', '.join(both)} both fixed and varying")
        if len(set(names)) != len(names):
            raise ValueError(f"{name}: a varying signal is named twice in {names}")
        self._codec = codec
        self._spec = spec
        self._base = _pack(
            name, tuple(f for f in spec.fields if f.name not in names), signals, True
        )
        by_name = {f.name: f for f in spec.fields}
        self._fast = tuple(_fast_field(by_name[n]) for n in names)
        self._names = names
        self._fields = tuple(f for f in spec.fields if f.name in names)  # the matrix's order

    def encode(self, *values: float | int, counter: int | None = None) -> can.Message:
        """The frame with the varying signals at ``values`` (in the order they were named);
        ``counter`` as for :meth:`Codec.encode`."""
        spec = self._spec
        fast = self._fast
        if len(values) == 1 == len(fast):  # the common case, a tick: shifted in as it is
            value = values[0]
            if type(value) is int and value in fast[0][2]:
                return self._codec._protect(spec, self._base | value << fast[0][0], counter)
        if len(values) != len(fast):
            raise TypeError(f"{spec.name}: {len(fast)} varying value(s), got {len(values)}")
        word = self._base
        for (start, mask, direct, lo, hi, offset, scale, raw_lo, raw_hi), value in zip(
            fast, values, strict=True
        ):
            if type(value) is int and value in direct:  # the raw value is the value itself
                word |= value << start
                continue
            if type(value) is float and lo <= value <= hi:
                raw = round((value - offset) / scale)
                if raw_lo <= raw <= raw_hi:
                    word |= (raw & mask) << start
                    continue
            signals = dict(zip(self._names, values, strict=True))
            word = self._base | _pack(spec.name, self._fields, signals, True)
            break
        return self._codec._protect(spec, word, counter)


#: What :meth:`FrameTemplate.encode` needs of a varying field, flat (a tuple unpacks faster
#: than attributes read): its start bit and mask, the ``int`` values it shifts in as they
#: are, the ``float`` range it packs without the codec's clamps (empty for a wrapping
#: signal), its offset and scale, and its raw range.
_FastField = tuple[int, int, range, float, float, float, float, int, int]


def _fast_field(f: _Field) -> _FastField:
    if f.policy == _CHECK:
        lo, hi = f.lo, f.hi
    elif f.policy == _SATURATE:  # within both the limits and the field, nothing is clamped
        lo, hi = max(f.lo, f.field_lo), min(f.hi, f.field_hi)
    else:
        lo, hi = math.inf, -math.inf
    return (f.start, f.mask, _direct_raws(f), lo, hi, f.offset, f.scale, f.raw_lo, f.raw_hi)


def _direct_raws(f: _Field) -> range:
    """The ``int`` values :func:`_pack` packs as themselves into field ``f`` (with range
    checks): within the raw range and, for a range-checked or saturated signal, within its
    limits. Empty unless the signal is unscaled."""
    if not f.identity:
        return range(0)
    lo, hi = f.raw_lo, f.raw_hi
    if f.policy != _WRAP:
        lo, hi = max(lo, math.ceil(f.lo)), min(hi, math.floor(f.hi))
    if f.sign_bit:  # a negative raw value must be masked into the field
        lo = max(lo, 0)
    return range(lo, hi + 1)
