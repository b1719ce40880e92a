"""The observer's answers to an estimate as frames: ``OBS_Pressure`` and ``OBS_Fault``.

The daemon publishes both per ``TCU_Pressure``; ``benchmarks/observer_step.py`` times this
same code. ``OBS_Fault`` mostly says "no fault": its content then only changes by its
``Step_Tick``, so that frame comes from a :class:`rig.codec.FrameTemplate` (the no-fault
signals packed once; per frame the tick, the E2E counter and the CRC), the bytes
:meth:`Codec.encode` of :meth:`Estimate.fault_signals` gives. While an alarm is in force
only its confidence and time since onset change besides the tick: one template per fault
class packs those three.
"""

from __future__ import annotations

import can

from rig.codec import Codec
from rig.diagnosis.detector import ALARM_VARYING, CLASS_CODES
from rig.faults import FaultClass
from rig.observer.core import NO_FAULT, Estimate
from rig.vocab import OBS_FAULT, OBSERVED


class Answers:
    """Encodes an :class:`Estimate`'s ``OBS_Pressure`` and ``OBS_Fault`` frames, on
    ``codec``'s E2E counter sequences (one per message, as for :meth:`Codec.encode`)."""

    def __init__(self, codec: Codec) -> None:
        self.codec = codec
        self._no_fault = codec.template(OBS_FAULT, NO_FAULT, "Step_Tick")
        self._alarm = {
            fault_class: codec.template(
                OBS_FAULT,
                {"Fault_Detected": 1, "Fault_Class": CLASS_CODES[fault_class]},
                ALARM_VARYING,
            )
            for fault_class in FaultClass
        }

    def pressure(self, estimate: Estimate) -> can.Message:
        """The ``OBS_Pressure`` frame of ``estimate``."""
        return self.codec.encode(OBSERVED, estimate.signals())

    def fault(self, estimate: Estimate) -> can.Message:
        """The ``OBS_Fault`` frame of ``estimate`` (its :meth:`Estimate.fault_signals`)."""
        alarm = estimate.alarm
        if alarm is None:
            return self._no_fault.encode(estimate.step_tick)
        return self._alarm[alarm.fault_class].encode(*alarm.varying(estimate.step_tick))
