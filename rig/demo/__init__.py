"""``rig demo``: the paper reproduced end to end on the rig.

Bus up, identification experiments recorded through the emulated TCU, the RNNs
identified from those logs, the observer started with them, the validation
experiments run with the observer live, and a report that sets the rig beside
the paper. :func:`run_demo` (:mod:`rig.demo.demo`) is the whole job; its
configuration and result are in :mod:`rig.demo.result`, which
:mod:`rig.demo.report` writes out; :mod:`rig.demo.live` reads the live
observer's frames back from the logs. Imports go one way: result <- report <- demo.
"""

from rig.demo.demo import STAGES, run_demo
from rig.demo.result import DemoConfig, DemoResult

__all__ = ["STAGES", "DemoConfig", "DemoResult", "run_demo"]
