"""``rig demo``: the paper reproduced end to end on the rig.

Bus up, identification experiments recorded through the emulated TCU, the RNNs
identified from those logs, the observer started with them, the validation
experiments run with the observer live, and a report that sets the rig beside
the paper. :func:`run_demo` (:mod:`rig.demo.demo`) is the whole job; its
configuration and result are in :mod:`rig.demo.result`, which
:mod:`rig.demo.report` writes out; :mod:`rig.demo.live` reads the live
observer's frames back from the logs. Imports go one way (result <- report <-
demo), and names are exported lazily, so importing one module loads no other.
"""

from rig.lazy import lazy_exports

_EXPORTS = {
    "STAGES": "rig.demo.demo",
    "run_demo": "rig.demo.demo",
    "DemoConfig": "rig.demo.result",
    "DemoResult": "rig.demo.result",
}

__all__ = list(_EXPORTS)

__getattr__ = lazy_exports(__name__, globals(), _EXPORTS)
