"""The runtime pressure observer: one :class:`Observer` core for the daemon and offline runs.

- :class:`Observer`: feed it frames; every valid ``TCU_Pressure`` gives an
  :class:`Estimate` (one-step prediction, free-run estimate, residual, validity).
- :class:`ObserverDaemon`: ``rig observe`` on the bus (``OBS_Pressure``, ``OBS_Status``, and
  with the detector's calibration ``OBS_Fault``); :class:`Answers` encodes those two
  answers to an estimate.
- :func:`observe_log` / :func:`observe_frames`: ``rig observe --log``, as fast as it can;
  :func:`write_report` writes ``metrics.json`` (the identifier's shape) and plots.
- :func:`load_observer_model`: the combined MPC+APC model from a models directory;
  :func:`load_observer`: that model and the detector's calibration beside it.
"""

from rig.observer.answers import Answers
from rig.observer.core import Estimate, Observer, StepModel, StepPredictor
from rig.observer.daemon import ObserverDaemon
from rig.observer.models import ObserverModels, load_observer, load_observer_model
from rig.observer.offline import OfflineRun, observe_frames, observe_log
from rig.observer.report import write_report
from rig.observer.stats import LatencyWindow, ObserverStats

__all__ = [
    "Answers",
    "Estimate",
    "LatencyWindow",
    "Observer",
    "ObserverDaemon",
    "ObserverModels",
    "ObserverStats",
    "OfflineRun",
    "StepModel",
    "StepPredictor",
    "load_observer",
    "load_observer_model",
    "observe_frames",
    "observe_log",
    "write_report",
]
