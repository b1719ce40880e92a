"""Fault diagnosis on the observer's residuals: CUSUM detector, isolation, calibration, offline
evaluation over logs (:func:`evaluate_log`), and the fault campaign's report.

Names are imported lazily.
"""

from __future__ import annotations

from rig.lazy import lazy_exports

_EXPORTS = {
    "Alarm": "rig.diagnosis.detector",
    "calibrate_frames": "rig.diagnosis.evaluate",
    "Calibration": "rig.diagnosis.detector",
    "Detector": "rig.diagnosis.detector",
    "Diagnosis": "rig.diagnosis.evaluate",
    "calibrate": "rig.diagnosis.detector",
    "load_calibration": "rig.diagnosis.calfile",
    "save_calibration": "rig.diagnosis.calfile",
    "diagnose_frames": "rig.diagnosis.evaluate",
    "evaluate_log": "rig.diagnosis.evaluate",
    "experiment_frames": "rig.diagnosis.traffic",
    "residuals": "rig.diagnosis.evaluate",
}

__all__ = list(_EXPORTS)


__getattr__ = lazy_exports(__name__, globals(), _EXPORTS)
