"""Encode, protect, check and decode every frame of the CAN matrix.

Each message carries AUTOSAR E2E profile 2 protection: a CRC-8/AUTOSAR in
byte 0 over bytes 1-7 and a data ID, and a 4-bit sequence counter in the low
nibble of byte 1 that also selects the data ID from the message's 16-entry
``E2E_DataIDList`` DBC attribute.  The CRC is computed with
:func:`cantools.autosar.compute_profile2_crc`; signals are packed by the
cached :class:`cantools.database.can.Message` objects.

Signals whose DBC attribute ``Overflow`` is ``Wrap`` are encoded modulo their
bit range, ``Saturate`` ones are clamped, all others are range-checked
against the DBC minimum and maximum on encode and on decode.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import cantools
from cantools.autosar import compute_profile2_crc

import rig
from rig.errors import ConfigError, E2EError

DLC = 8
COUNTER_MODULUS = 16


@dataclass(slots=True)
class Frame:
    """A decoded, E2E-checked frame: payload signals (physical values), E2E counter, bus timestamp."""

    name: str
    signals: dict[str, float | int]
    counter: int
    timestamp: float
    frame_id: int


@dataclass(slots=True)
class _Spec:
    """Everything the codec needs about one message, resolved once."""

    name: str
    frame_id: int
    message: Any  # cantools Message
    data_ids: tuple[int, ...]
    crc_signal: str
    counter_signal: str
    payload: tuple[str, ...]
    defaults: dict[str, float | int]
    checked: tuple[
        tuple[str, float, float, str], ...
    ]  # name, minimum, maximum (+- half a step), limits text
    wrapped: tuple[tuple[str, float, int], ...]  # name, scale, modulus (raw)
    saturated: tuple[tuple[str, float, float], ...]  # name, minimum, maximum
    fields: tuple[tuple[str, float, float, str], ...]  # bit-field limits, as ``checked``


class Codec:
    """The CAN matrix of the rig: ``encode(name, signals) -> can.Message``, ``decode(msg) -> Frame``.

    One instance keeps one E2E sequence counter per message for encoding;
    it is not thread-safe (use one per sending thread).
    """

    def __init__(self, dbc_path: str | Path = rig.DBC_PATH) -> None:
        self.dbc_path = Path(dbc_path)
        try:
            self.db = cantools.database.load_file(str(self.dbc_path), strict=True)
        except (OSError, cantools.database.UnsupportedDatabaseFormatError) as exc:
            raise ConfigError(f"{self.dbc_path}: cannot load CAN matrix: {exc}") from None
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
        purpose). Raises :class:`E2EError` with reason ``unknown`` or ``range``.
        """
        spec = self._spec(name)
        unknown = signals.keys() - spec.defaults.keys()
        if unknown:
            raise KeyError(f"{name}: no signal(s) {', '.join(sorted(unknown))}")
        values = dict(spec.defaults)
        values.update(signals)
        for signal, scale, modulus in spec.wrapped:
            values[signal] = (round(values[signal] / scale) % modulus) * scale
        for signal, minimum, maximum in spec.saturated:
            values[signal] = min(max(values[signal], minimum), maximum)
        limits = spec.checked if check_range else spec.fields
        for signal, minimum, maximum, text in limits:
            value = values[signal]
            if not minimum <= value <= maximum:  # also catches NaN
                raise E2EError("range", f"{name}: {signal} {value:g}{text}")
        for signal, value in values.items():
            if not isinstance(value, (int, float)):
                values[signal] = float(value)
        if counter is None:
            counter = self._next_counter[name]
            self._next_counter[name] = (counter + 1) % COUNTER_MODULUS
        elif not 0 <= counter < COUNTER_MODULUS:
            raise E2EError("range", f"{name}: counter {counter} outside 0..15")
        values[spec.counter_signal] = counter
        payload = bytearray(spec.message.encode(values, strict=False))
        payload[0] = compute_profile2_crc(payload, spec.data_ids[counter])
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
        data = bytes(msg.data)
        if len(data) != DLC or msg.dlc != DLC or msg.is_remote_frame:
            raise E2EError(
                "dlc", f"{spec.name}: DLC {msg.dlc} ({len(data)} data bytes), expected {DLC}"
            )
        counter = data[1] & 0x0F
        crc = compute_profile2_crc(data, spec.data_ids[counter])
        if crc != data[0]:
            raise E2EError(
                "crc", f"{spec.name}: CRC 0x{data[0]:02X}, expected 0x{crc:02X} (counter {counter})"
            )
        signals = spec.message.decode(data, decode_choices=False)
        del signals[spec.crc_signal], signals[spec.counter_signal]
        for signal, minimum, maximum, text in spec.checked:
            value = signals[signal]
            if not minimum <= value <= maximum:
                raise E2EError("range", f"{spec.name}: {signal} {value:g}{text}")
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
                f"{where}: needs {crc_signal} at bit 0 (8 bits) and {counter_signal} at bit 8 (4 bits)"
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
        payload, defaults, checked, wrapped, saturated, fields = [], {}, [], [], [], []
        for signal in message.signals:
            raw_lo, raw_hi = (
                (-(1 << signal.length - 1), (1 << signal.length - 1) - 1)
                if signal.is_signed
                else (0, (1 << signal.length) - 1)
            )
            field = tuple(
                sorted(
                    (raw_lo * signal.scale + signal.offset, raw_hi * signal.scale + signal.offset)
                )
            )
            minimum = field[0] if signal.minimum is None else signal.minimum
            maximum = field[1] if signal.maximum is None else signal.maximum
            initial = signal.initial if isinstance(signal.initial, (int, float)) else None
            defaults[signal.name] = (
                initial if initial is not None else (0 if minimum <= 0 <= maximum else minimum)
            )
            if signal.name in (crc_signal, counter_signal):
                continue
            payload.append(signal.name)
            fields.append(
                (
                    signal.name,
                    field[0] - abs(signal.scale) / 2,
                    field[1] + abs(signal.scale) / 2,
                    f" does not fit the {signal.length}-bit field",
                )
            )
            overflow = signal.dbc.attributes.get("Overflow") if signal.dbc else None
            policy = overflow.definition.choices[overflow.value] if overflow is not None else "None"
            tolerance = abs(signal.scale) / 2  # one half resolution step absorbs float rounding
            if policy == "Wrap":
                if signal.offset != 0 or signal.is_signed:
                    raise ConfigError(
                        f"{where}: wrapping signal {signal.name} must be unsigned without offset"
                    )
                wrapped.append((signal.name, signal.scale, 1 << signal.length))
            elif policy == "Saturate":
                saturated.append((signal.name, minimum, maximum))
            else:
                text = (
                    f"{' ' + signal.unit if signal.unit else ''} outside {minimum:g}..{maximum:g}"
                )
                checked.append((signal.name, minimum - tolerance, maximum + tolerance, text))
        return _Spec(
            message.name,
            message.frame_id,
            message,
            data_ids,
            crc_signal,
            counter_signal,
            tuple(payload),
            defaults,
            tuple(checked),
            tuple(wrapped),
            tuple(saturated),
            tuple(fields),
        )
