"""System identification: the paper's NARX networks trained by Levenberg-Marquardt, neural
state-space models trained by the same engine, ARX and Hammerstein baselines, the combined
MPC-APC model, metrics and model files.

Names are imported lazily: loading and running a model (the observer) needs numpy
only, training loads torch and filtering scipy.signal when they are used.
"""

from rig.lazy import lazy_exports

_EXPORTS = {
    "ArxModel": "rig.ident.baselines",
    "HammersteinModel": "rig.ident.baselines",
    "fit_arx": "rig.ident.baselines",
    "fit_hammerstein": "rig.ident.baselines",
    "CombinedModel": "rig.ident.combined",
    "DelayModel": "rig.ident.delays",
    "DelayPredictor": "rig.ident.delays",
    "DelayStructure": "rig.ident.delays",
    "Normalisation": "rig.ident.delays",
    "lowpass": "rig.ident.filtering",
    "ErrorMetrics": "rig.ident.metrics",
    "Evaluation": "rig.ident.metrics",
    "error_metrics": "rig.ident.metrics",
    "rms_reduction": "rig.ident.metrics",
    "load_model": "rig.ident.modelfile",
    "save_model": "rig.ident.modelfile",
    "NarxModel": "rig.ident.narx",
    "StateSpaceModel": "rig.ident.statespace",
    "TrainConfig": "rig.ident.train",
    "train_narx": "rig.ident.train",
    "train_narx_segments": "rig.ident.train",
    "train_segments": "rig.ident.train",
}

__all__ = list(_EXPORTS)

__getattr__ = lazy_exports(__name__, globals(), _EXPORTS)
