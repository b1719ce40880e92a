"""The TCU's fault injector: physical faults in the plant, sensor faults on ``P_Eff``, bus faults
on ``TCU_Pressure``, and the ``HIL_FaultCmd`` receiver.

:class:`FaultInjector` is driven by :class:`rig.tcu.core.TcuCore` once per plant step
(``step`` is the TCU's step count, 0 for the first step):

* :meth:`before_step` sets the plant parameters of the active physical faults
  (each scales one parameter, named in docs/faults.md, by ``1 + (magnitude - 1) * level``,
  ``level`` ramping 0 -> 1 over ``ramp``) and restores them when a fault ends;
* :meth:`sense` applies the sensor faults to the transducer's ``P_Eff`` (before the
  transducer clamps it to its span);
* :meth:`transmit` applies the bus faults to the step's ``TCU_Pressure`` frame.

Each fault's ground truth (kind, class, magnitude, onset step and the ``Step_Tick`` of
its first faulty frame) is kept in :attr:`FaultInjector.records` for the TCU's result
report and a log's sidecar.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import can
import numpy as np

from rig.codec import Codec
from rig.errors import ConfigError, E2EError
from rig.faults.spec import BY_CODE, CLEAR_ALL, FaultClass, FaultSpec
from rig.vocab import FAULT_COMMAND, STEP_S


def steps_of(seconds: float) -> int:
    """Plant steps in ``seconds`` (rounded)."""
    return round(seconds / STEP_S)


@dataclass
class FaultCommandStats:
    """``HIL_FaultCmd`` frames by outcome (``TCU_FaultStatus``)."""

    accepted: int = 0
    rej_crc: int = 0
    rej_code: int = 0
    rej_other: int = 0

    @property
    def rejected(self) -> int:
        return self.rej_crc + self.rej_code + self.rej_other


@dataclass
class ActiveFault:
    """A scheduled fault: its spec, steps and ground-truth record."""

    spec: FaultSpec
    onset_step: int
    source: str
    end_step: int | None = None
    record: dict = field(default_factory=dict)
    held: float | None = None  # stuck-at value

    def level(self, step: int) -> float:
        """0 before onset and after the end, ramping to 1 over ``ramp`` s."""
        if step < self.onset_step or (self.end_step is not None and step >= self.end_step):
            return 0.0
        ramp = steps_of(self.spec.ramp)
        if ramp <= 0:
            return 1.0
        return min(1.0, (step - self.onset_step + 1) / ramp)


class FaultInjector:
    """The faults of one TCU around one plant; see the module docstring for the call order."""

    def __init__(self, plant, codec: Codec | None = None, seed: int | None = None) -> None:
        self.plant = plant
        #: The plant's healthy parameters, which physical faults scale (a stand-in plant
        #: without parameters takes sensor and bus faults only).
        self.healthy = getattr(plant, "params", None)
        self.codec = codec or Codec()
        self.faults: list[ActiveFault] = []
        self.records: list[dict] = []
        self.stats = FaultCommandStats()
        self.command_id = self.codec.frame_id(FAULT_COMMAND)
        self._rng = np.random.default_rng(seed)
        self._factors: dict[str, float] = {}
        self._delayed: list[tuple[int, can.Message]] = []
        self._mask = 0

    # -- scheduling -----------------------------------------------------------------

    def schedule(self, spec: FaultSpec, now_step: int = 0, source: str = "cli") -> ActiveFault:
        """Arm ``spec``: onset ``spec.onset`` s after step ``now_step``."""
        onset = now_step + steps_of(spec.onset)
        end = onset + steps_of(spec.duration) if spec.duration > 0 else None
        record = {
            **spec.as_dict(),
            "code": spec.definition.code,
            "source": source,
            "onset_step": onset,
            "end_step": end,
            "onset_tick": None,
        }
        fault = ActiveFault(spec, onset, source, end, record)
        self.faults.append(fault)
        self.records.append(record)
        return fault

    def clear_all(self, now_step: int) -> None:
        """End every fault from step ``now_step`` on (records keep their ``end_step``)."""
        for fault in self.faults:
            if fault.end_step is None or fault.end_step > now_step:
                fault.end_step = max(now_step, fault.onset_step)
                fault.record["end_step"] = fault.end_step
        self.faults.clear()

    def receive(self, msg: can.Message, now_step: int) -> FaultSpec | None:
        """Check one ``HIL_FaultCmd`` frame and schedule its fault; rejected frames are counted.

        CRC (with the data ID), DLC, code and magnitude limits are checked. The counter
        is not: the message is sent on event, each ``rig fault`` a new sender starting
        at 0, so a repeated counter is the normal case, not a stale frame.
        """
        stats = self.stats
        try:
            frame = self.codec.decode(msg)
        except E2EError as exc:
            if exc.reason == "crc":
                stats.rej_crc += 1
            else:
                stats.rej_other += 1
            return None
        signals = frame.signals
        code = int(signals["Fault_Code"])
        if code == CLEAR_ALL:
            stats.accepted += 1
            self.clear_all(now_step)
            return None
        kind = BY_CODE.get(code)
        if kind is None:
            stats.rej_code += 1
            return None
        try:
            spec = FaultSpec(
                kind=kind.name,
                onset=float(signals["Fault_Onset_Delay"]),
                magnitude=None if kind.fixed else float(signals["Fault_Magnitude"]),
                ramp=float(signals["Fault_Ramp"]),
                duration=float(signals["Fault_Duration"]),
            )
        except ConfigError:
            stats.rej_other += 1
            return None
        stats.accepted += 1
        self.schedule(spec, now_step, source="bus")
        return spec

    # -- per step -------------------------------------------------------------------

    @property
    def active_mask(self) -> int:
        """``TCU_FaultStatus.Active_Faults`` of the last step: bit ``code - 1`` per active fault."""
        return self._mask

    def before_step(self, step: int) -> None:
        """Set the plant's parameters for step ``step`` and note which faults are active."""
        mask = 0
        factors: dict[str, float] = {}
        for fault in self.faults:
            level = fault.level(step)
            if level <= 0.0:
                continue
            kind = fault.spec.definition
            mask |= 1 << (kind.code - 1)
            if kind.parameter is not None:
                factor = 1.0 + (fault.spec.value - 1.0) * level
                factors[kind.parameter] = factors.get(kind.parameter, 1.0) * factor
        self._mask = mask
        if factors != self._factors:
            base = self.healthy
            if base is None:
                raise ConfigError("a physical fault needs a plant with parameters")
            params = base.replace(
                {key: base[key] * factor for key, factor in factors.items()},
                source="faults",
            )
            self.plant.set_params(params)
            self._factors = factors

    def sense(self, step: int, p_eff: float) -> float:
        """The transducer's ``P_Eff`` at step ``step`` under the active sensor faults."""
        for fault in self.faults:
            kind = fault.spec.definition
            if kind.fault_class is not FaultClass.SENSOR:
                continue
            level = fault.level(step)
            if level <= 0.0:
                continue
            m = fault.spec.value
            name = kind.name
            if name == "offset":
                p_eff += m * level
            elif name == "gain":
                p_eff *= 1.0 + (m - 1.0) * level
            elif name == "drift":
                p_eff += m * (step - fault.onset_step + 1) * STEP_S
            elif name == "stuck":
                if fault.held is None:
                    fault.held = p_eff
                p_eff = fault.held
            elif name == "noise":
                p_eff += m * level * float(self._rng.standard_normal())
            elif name == "dropout":
                p_eff = 0.0
        return p_eff

    def transmit(self, step: int, frame: can.Message) -> list[can.Message]:
        """The frames actually sent for step ``step``'s ``TCU_Pressure`` ``frame``."""
        delay = 0
        out = [frame]
        for fault in self.faults:
            kind = fault.spec.definition
            if kind.fault_class is not FaultClass.BUS or fault.level(step) <= 0.0:
                continue
            m = fault.spec.value
            if kind.name == "delay":
                delay = max(delay, round(m))
            elif self._rng.random() < m * fault.level(step):
                if kind.name == "drop":
                    out = []
                elif kind.name == "corrupt":
                    out = [_bad_crc(f) for f in out]
                elif kind.name == "repeat":
                    out = out + out
        if delay:
            self._delayed.extend((step + delay, f) for f in out)
            out = []
        if self._delayed:
            due = [f for release, f in self._delayed if release <= step or not delay]
            self._delayed = [(r, f) for r, f in self._delayed if r > step and delay]
            out = due + out
        return out

    def mark_sent(self, step: int, tick: int) -> None:
        """Record the ``Step_Tick`` of the first step each fault was active in."""
        for fault in self.faults:
            if fault.record["onset_tick"] is None and fault.level(step) > 0.0:
                fault.record["onset_tick"] = tick

    def status_signals(self) -> dict[str, float | int]:
        """The ``TCU_FaultStatus`` signals."""
        stats = self.stats
        return {
            "Active_Faults": self._mask,
            "Fault_Cmd_Accepted": stats.accepted,
            "Fault_Rej_CRC": stats.rej_crc,
            "Fault_Rej_Code": stats.rej_code,
            "Fault_Rej_Other": stats.rej_other,
        }

    def summary(self) -> dict[str, object]:
        """Ground truth and command counts, for the TCU's result report."""
        return {
            "faults": [dict(record) for record in self.records],
            "fault_commands": {
                "accepted": self.stats.accepted,
                "rej_crc": self.stats.rej_crc,
                "rej_code": self.stats.rej_code,
                "rej_other": self.stats.rej_other,
            },
        }


def _bad_crc(frame: can.Message) -> can.Message:
    data = bytearray(frame.data)
    data[0] ^= 0xFF
    return can.Message(
        arbitration_id=frame.arbitration_id,
        data=data,
        is_extended_id=frame.is_extended_id,
        timestamp=frame.timestamp,
    )
