"""Fleet campaigns: Monte-Carlo over plant units x oil temperatures x experiments on Dask.

``read_fleet(path)`` reads a fleet description (:mod:`rig.fleet.spec`), ``run_fleet``
runs its ``evaluate`` or ``identify`` tasks (:mod:`rig.fleet.tasks`) on an embedded
loopback cluster or an existing one (:mod:`rig.fleet.engine`) into a run directory
(:mod:`rig.fleet.store`) and writes the report (:mod:`rig.fleet.report`). Docs: docs/fleet.md.
"""

from rig.lazy import lazy_exports

_EXPORTS = {
    "FleetSpec": "rig.fleet.spec",
    "parse_fleet": "rig.fleet.spec",
    "read_fleet": "rig.fleet.spec",
    "run_fleet": "rig.fleet.run",
    "make_tasks": "rig.fleet.tasks",
    "run_task": "rig.fleet.tasks",
}

__all__ = list(_EXPORTS)

__getattr__ = lazy_exports(__name__, globals(), _EXPORTS)
