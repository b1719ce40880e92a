"""Load the model the observer runs: the identifier's combined MPC+APC model.

A models directory holds one combined model, or one per oil temperature band in
subdirectories ``oil<T>C`` (for example ``oil-20C``, ``oil40C``, ``oil90C``, as
``rig identify --simulate --oil-temp T ...`` writes them): a :class:`ScheduledModel`, which
the observer runs at the trained temperature nearest the ``TCU_Status.Oil_Temp`` it reads.

A models directory may also hold the detector's calibration, ``diagnosis.npz``
(:mod:`rig.diagnosis.calfile`), fitted on healthy residuals of exactly these models:
:func:`load_observer` loads both through the one model loader (:func:`rig.ident.load_model`)
and refuses a calibration made for other models (its ``model_sha256`` against
:func:`models_fingerprint`).
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from pathlib import Path

from rig.diagnosis.calfile import CALIBRATION_FILE, load_calibration
from rig.diagnosis.detector import Calibration
from rig.errors import ConfigError, ModelFileError
from rig.ident import CombinedModel, DelayModel, load_model
from rig.ident.filtering import CausalLowpass
from rig.ident.modelfile import read_header

#: In a models directory: the combined model, or else its two parts.
COMBINED_FILE = "combined.npz"
PART_FILES = ("mpc.npz", "apc.npz")
#: A temperature band's subdirectory of a models directory: ``oil<T>C``.
BAND_DIR = re.compile(r"^oil(-?\d+(?:\.\d+)?)C$")


def band_dir_name(oil_temp_c: float) -> str:
    """The subdirectory name of the band trained at ``oil_temp_c`` (``oil-20C``, ``oil40C``)."""
    return f"oil{oil_temp_c:g}C"


def trained_oil_temps(model: object) -> list[float]:
    """The oil temperatures (deg C) a model was trained at, from its parts' headers (``[]`` when
    none says)."""
    if isinstance(model, ScheduledModel):
        return sorted({t for _, band in model.bands for t in trained_oil_temps(band)})
    parts = [model]
    if isinstance(model, CombinedModel):
        parts = [model.mpc, model.apc] + ([] if model.coupled is None else [model.coupled])
    temps = {float(t) for part in parts for t in getattr(part, "meta", {}).get("oil_temps_c", [])}
    return sorted(temps)


@dataclass(frozen=True)
class ScheduledModel:
    """Combined models scheduled by oil temperature: ``bands`` ``(T, model)``, ascending in T."""

    bands: tuple[tuple[float, CombinedModel], ...]

    def __post_init__(self) -> None:
        if not self.bands:
            raise ConfigError("a temperature schedule needs at least one model")

    def for_oil_temp(self, oil_temp_c: float | None) -> CombinedModel:
        """The band nearest ``oil_temp_c`` (the coldest one while the temperature is unknown)."""
        if oil_temp_c is None:
            return self.bands[0][1]
        return min(self.bands, key=lambda band: abs(band[0] - oil_temp_c))[1]

    def predictor(self):
        return self.for_oil_temp(None).predictor()

    @property
    def prefilter(self) -> dict | None:
        return self.for_oil_temp(None).prefilter


@dataclass(frozen=True)
class ObserverModels:
    """What ``rig observe`` runs: the model, the detector's calibration (``None``: no
    diagnosis), and the fingerprint of the model files (:func:`models_fingerprint`)."""

    model: CombinedModel | ScheduledModel
    calibration: Calibration | None
    fingerprint: str


def load_observer(models: Path, calibration: bool = True) -> ObserverModels:
    """The model of ``models`` (as :func:`load_observer_model`) and, in a directory, its
    calibration ``diagnosis.npz`` when there is one (unless ``calibration`` is false).

    Raises :class:`~rig.errors.ModelFileError` naming the file and the field for a bad model
    or calibration file, and for a calibration whose ``model_sha256`` is not these models'.
    """
    models = Path(models)
    model, files = _load_models(models)
    fingerprint = models_fingerprint(files)
    path = models / CALIBRATION_FILE
    if not calibration or not models.is_dir() or not (path.exists() or path.is_symlink()):
        return ObserverModels(model, None, fingerprint)
    return ObserverModels(model, load_calibration_for(path, models, fingerprint), fingerprint)


def load_calibration_for(path: Path, models: Path, fingerprint: str) -> Calibration:
    """The calibration file at ``path``, which must have been fitted on the models of
    ``models`` (``fingerprint``: :func:`models_fingerprint` of their files); raises
    :class:`~rig.errors.ModelFileError` naming the file and the field otherwise."""
    fitted = load_calibration(path)
    if fitted.model_sha256 != fingerprint:
        raise ModelFileError(
            f"{path}: field model_sha256: calibrated for other models than those in {models} "
            "(recalibrate: rig observe --models DIR --calibrate LOG...)"
        )
    return fitted


def models_fingerprint(files: list[Path]) -> str:
    """The sha256 over the weights' checksums (``arrays_sha256``) of the model ``files``,
    in order: what a calibration names as the models it was fitted on."""
    digest = hashlib.sha256()
    for path in files:
        digest.update(str(read_header(path).get("arrays_sha256")).encode() + b"\n")
    return digest.hexdigest()


def load_observer_model(models: Path) -> CombinedModel | ScheduledModel:
    """The combined model from ``models`` (a directory or one ``.npz`` file).

    A directory must hold ``combined.npz``, or ``mpc.npz`` and ``apc.npz``,
    which are combined as in the paper's Fig. 6; or only ``oil<T>C`` subdirectories, each
    holding one of those, which give a :class:`ScheduledModel`. A model the identifier marked
    rejected is refused. Raises
    :class:`~rig.errors.ModelFileError` naming what is missing or bad (its
    ``prefilter`` too, so a reload never swaps in a model the observer cannot
    run); loading never executes code from the file (:func:`rig.ident.load_model`).
    """
    return _load_models(Path(models))[0]


def _load_models(models: Path) -> tuple[CombinedModel | ScheduledModel, list[Path]]:
    """The model of ``models`` and the files it was loaded from."""
    if models.is_dir() and not (models / COMBINED_FILE).is_file():
        bands = sorted(
            (float(match.group(1)), sub)
            for sub in models.iterdir()
            if not sub.is_symlink() and sub.is_dir() and (match := BAND_DIR.match(sub.name))
        )
        if bands:
            loaded = [(t, _load_one(sub)) for t, sub in bands]
            schedule = ScheduledModel(tuple((t, model) for t, (model, _) in loaded))
            return schedule, [path for _, (_, files) in loaded for path in files]
    return _load_one(models)


def _load_one(models: Path) -> tuple[CombinedModel, list[Path]]:
    if models.is_dir():
        combined = models / COMBINED_FILE
        if combined.is_file():
            model = load_model(combined)
            where = combined
            files = [combined]
        else:
            mpc_path, apc_path = (models / name for name in PART_FILES)
            if not (mpc_path.is_file() and apc_path.is_file()):
                raise ModelFileError(
                    f"{models}: no {COMBINED_FILE}, nor {' and '.join(PART_FILES)} "
                    "(train them with `rig identify`)"
                )
            files = [mpc_path, apc_path]
            parts = [load_model(path) for path in files]
            for path, part in zip((mpc_path, apc_path), parts, strict=True):
                if not isinstance(part, DelayModel):
                    raise ModelFileError(f"{path}: a {part.kind} model, not one MPC or APC part")
            try:
                model = CombinedModel(*parts)
            except ConfigError as exc:
                raise ModelFileError(f"{models}: {exc}") from None
            where = models
    else:
        model = load_model(models)
        where = models
        files = [models]
    if not isinstance(model, CombinedModel):
        raise ModelFileError(
            f"{where}: a {getattr(model, 'kind', type(model).__name__)} model, the observer needs "
            "the combined MPC+APC model (inputs PCSV and SOL duty)"
        )
    if model.prefilter is not None:
        try:
            CausalLowpass.from_header(model.prefilter, channels=3)
        except ConfigError as exc:
            raise ModelFileError(f"{where}: {exc}") from None
    return model, files
