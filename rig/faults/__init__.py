"""Fault injection in the emulated TCU: the catalogue, the SPEC syntax and the injector.

Names are imported lazily, so ``rig fault --help`` starts without the codec.
"""

from __future__ import annotations

from rig.lazy import lazy_exports

_EXPORTS = {
    "BY_CODE": "rig.faults.spec",
    "BY_NAME": "rig.faults.spec",
    "CLEAR_ALL": "rig.faults.spec",
    "KINDS": "rig.faults.spec",
    "FaultClass": "rig.faults.spec",
    "FaultCommandStats": "rig.faults.injector",
    "FaultInjector": "rig.faults.injector",
    "FaultKind": "rig.faults.spec",
    "FaultSpec": "rig.faults.spec",
    "parse_spec": "rig.faults.spec",
}

__all__ = list(_EXPORTS)


__getattr__ = lazy_exports(__name__, globals(), _EXPORTS)
