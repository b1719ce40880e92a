"""The emulated TCU: plant, E2E command checks, failsafe, realtime and lockstep clocks.

``rig tcu`` is a separate process on the bus. It receives ``HIL_DutyCmd``, runs
:class:`rig.plant.Plant` and sends ``TCU_Pressure`` every 10 ms step and
``TCU_Status`` plus ``TCU_CmdStats`` every 100 ms of plant time.

Names are imported lazily, so ``rig tcu --help`` starts without the codec.
"""

from __future__ import annotations

from rig.lazy import lazy_exports

_EXPORTS = {
    "CLOCKS": "rig.vocab",
    "DeadlineSchedule": "rig.tcu.clock",
    "JitterStats": "rig.tcu.clock",
    "JitterSummary": "rig.tcu.clock",
    "STATUS_EVERY": "rig.vocab",
    "STEP_S": "rig.vocab",
    "Command": "rig.tcu.core",
    "CommandStats": "rig.tcu.core",
    "TcuConfig": "rig.tcu.core",
    "TcuCore": "rig.tcu.core",
    "TcuRunner": "rig.tcu.runner",
    "TcuSummary": "rig.tcu.runner",
}

__all__ = list(_EXPORTS)


__getattr__ = lazy_exports(__name__, globals(), _EXPORTS)
