"""The emulated TCU: plant, E2E command checks, failsafe, realtime and lockstep clocks.

``rig tcu`` is a separate process on the bus. It receives ``HIL_DutyCmd``, runs
:class:`rig.plant.Plant` and sends ``TCU_Pressure`` every 10 ms step and
``TCU_Status`` plus ``TCU_CmdStats`` every 100 ms of plant time.
"""

from rig.tcu.clock import DeadlineSchedule, JitterStats, JitterSummary
from rig.tcu.core import STATUS_EVERY, STEP_S, Command, CommandStats, TcuConfig, TcuCore
from rig.tcu.runner import CLOCKS, TcuRunner, TcuSummary

__all__ = [
    "CLOCKS",
    "STATUS_EVERY",
    "STEP_S",
    "Command",
    "CommandStats",
    "DeadlineSchedule",
    "JitterStats",
    "JitterSummary",
    "TcuConfig",
    "TcuCore",
    "TcuRunner",
    "TcuSummary",
]
