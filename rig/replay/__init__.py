"""Play a recorded CAN log back onto a bus with its original timing.

:func:`schedule` turns recorded frames into a drift-free absolute schedule
(filtering by id, speed factor, loops, idle-gap compression); :class:`Replayer`
sends it on a bus, waiting with a hybrid sleep-then-spin on
:func:`time.perf_counter`, and measures every frame's timing error in a
:class:`TimingReport`.
"""

from rig.replay.player import Replayer, wait_until
from rig.replay.schedule import schedule
from rig.replay.timing import TimingReport

__all__ = ["Replayer", "TimingReport", "schedule", "wait_until"]
