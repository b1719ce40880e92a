"""``rig demo``: the paper reproduced end to end on the rig.

Bus up, identification experiments recorded through the emulated TCU, the RNNs
identified from those logs, the observer started with them, the validation
experiments run with the observer live, and a report that sets the rig beside
the paper. :func:`run_demo` is the whole job; :mod:`rig.demo.live` reads the
live observer's frames back from the logs.
"""

from rig.demo.demo import STAGES, DemoConfig, DemoResult, run_demo

__all__ = ["STAGES", "DemoConfig", "DemoResult", "run_demo"]
