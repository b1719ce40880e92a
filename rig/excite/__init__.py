"""The experiment sender: a profile as ``HIL_DutyCmd`` frames, one per 10 ms step.

``lockstep`` waits for the ``TCU_Pressure`` answer carrying ``Step_Tick == k`` to
every step ``k``, in order, so an experiment runs as fast as the bus and the TCU
allow and is deterministic. With ``window=1`` step ``k + 1`` is sent only after
the answer to ``k``; a larger window keeps that many commands in flight, which
changes nothing the TCU computes (one step per command, in order) but hides the
bus round trip. ``realtime`` sends step ``k`` at
``start + k * 10 ms`` on the monotonic clock (drift-free) and counts the answers
it sees. ``Cmd_Tick`` is the step index (modulo the signal's range).

:class:`Exciter` and :class:`ExciteResult` are imported lazily, so command lines
read :data:`DEFAULT_WINDOW` without python-can and the codec. ``CLOCKS`` is
re-exported from :mod:`rig.vocab` for modules that still import it from here.
"""

from __future__ import annotations

from rig.lazy import lazy_exports
from rig.vocab import CLOCKS

#: Lockstep: commands sent ahead of their answers. The TCU still advances exactly one
#: step per command in order, so the experiment is the same as with a window of 1; a
#: window only hides the bus round trip.
DEFAULT_WINDOW = 32

_EXPORTS = {"Exciter": "rig.excite.exciter", "ExciteResult": "rig.excite.exciter"}

__all__ = ["CLOCKS", "DEFAULT_WINDOW", *_EXPORTS]


__getattr__ = lazy_exports(__name__, globals(), _EXPORTS)
