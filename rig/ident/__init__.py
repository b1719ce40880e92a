"""System identification: the paper's NARX networks trained by Levenberg-Marquardt,
ARX and Hammerstein baselines, the combined MPC-APC model, metrics and model files."""

from rig.ident.baselines import ArxModel, HammersteinModel, fit_arx, fit_hammerstein
from rig.ident.combined import CombinedModel
from rig.ident.delays import DelayModel, DelayPredictor, DelayStructure, Normalisation
from rig.ident.filtering import lowpass
from rig.ident.metrics import error_metrics, rms_reduction
from rig.ident.modelfile import load_model, save_model
from rig.ident.narx import NarxModel
from rig.ident.train import TrainConfig, train_narx

__all__ = [
    "ArxModel",
    "CombinedModel",
    "DelayModel",
    "DelayPredictor",
    "DelayStructure",
    "HammersteinModel",
    "NarxModel",
    "Normalisation",
    "TrainConfig",
    "error_metrics",
    "fit_arx",
    "fit_hammerstein",
    "load_model",
    "lowpass",
    "rms_reduction",
    "save_model",
    "train_narx",
]
