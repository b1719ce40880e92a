"""Closed-loop clutch-pressure control over the bus (``rig control``).

A controller process on the rig host reads ``TCU_Pressure`` every 10 ms step and
sends ``HIL_DutyCmd`` so that ``P_Eff`` tracks a pressure request:

- :mod:`rig.control.reference`: requests in bar (const, step, ramp, csv, shift presets);
- :mod:`rig.control.model`: the identified combined model as the controllers use it
  (rollouts with analytic Jacobians, steady-state map, line-pressure rule, FOPDT fit,
  the virtual sensor);
- :mod:`rig.control.controllers`: ``pi``, ``ilc`` and ``mpc`` behind one interface and a registry;
- :mod:`rig.control.loop`: the loop on the bus (lockstep or realtime), feedback loss and
  the safe duty;
- :mod:`rig.control.metrics`, :mod:`rig.control.plot`: per-run metrics and figures;
- :mod:`rig.control.stage`: the control stage of the main job.

Names are imported lazily, so the command line reads the registry without the bus stack.
"""

from __future__ import annotations

from rig.lazy import lazy_exports

#: Feedback sources: the TCU's pressure sensor, or the model's own free run (sensorless).
FEEDBACKS = ("sensor", "observer")

_EXPORTS = {
    "ControlModel": "rig.control.model",
    "VirtualSensor": "rig.control.model",
    "CONTROLLERS": "rig.control.controllers",
    "Controller": "rig.control.controllers",
    "Observation": "rig.control.controllers",
    "make_controller": "rig.control.controllers",
    "register": "rig.control.controllers",
    "ControlLoop": "rig.control.loop",
    "ControlRun": "rig.control.loop",
    "Reference": "rig.control.reference",
    "build_reference": "rig.control.reference",
    "read_reference": "rig.control.reference",
    "run_metrics": "rig.control.metrics",
    "plot_runs": "rig.control.plot",
    "run_control_stage": "rig.control.stage",
}

__all__ = ["FEEDBACKS", *_EXPORTS]

__getattr__ = lazy_exports(__name__, globals(), _EXPORTS)
