"""The generalization suite: how identified models do on signals, units and temperatures
they never saw.

Families of held-out signals (:mod:`rig.suite.families`: APRBS, chirps, shift-like
profiles, a slow random walk, multisines), each with its own seeds that are never
used for training or selection, run offline on the plant at several oil
temperatures and on units drawn from the production tolerance band
(:mod:`rig.suite.units`), scored with the identifier's metrics
(:func:`run_suite`), and a figure of where training and test samples lie
(:func:`coverage_figure`). docs/suite.md describes it.

>>> from rig import MODELS_DIR
>>> from rig.suite import run_suite
>>> table = run_suite(MODELS_DIR, units=1, temps=[40], families=["walk"], duration=3)
>>> [(row.family, row.unit, row.oil_temp_c) for row in table.rows]
[('walk', 'default', 40.0)]
"""

from rig.lazy import lazy_exports

_EXPORTS = {
    "BARS": "rig.suite.run",
    "SuiteRow": "rig.suite.run",
    "SuiteTable": "rig.suite.run",
    "Spread": "rig.suite.run",
    "run_suite": "rig.suite.run",
    "FAMILIES": "rig.suite.families",
    "Family": "rig.suite.families",
    "check_seeds": "rig.suite.families",
    "training_seeds": "rig.suite.families",
    "Unit": "rig.suite.units",
    "draw_unit": "rig.suite.units",
    "write_unit": "rig.suite.units",
    "coverage_figure": "rig.suite.coverage",
    "coverage_fraction": "rig.suite.coverage",
    "suite_samples": "rig.suite.coverage",
    "suite_report": "rig.suite.report",
}

__all__ = list(_EXPORTS)

__getattr__ = lazy_exports(__name__, globals(), _EXPORTS)
