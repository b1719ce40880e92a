"""Load the model the observer runs: the identifier's combined MPC+APC model."""

from __future__ import annotations

from pathlib import Path

from rig.errors import ConfigError, ModelFileError
from rig.ident import CombinedModel, DelayModel, load_model
from rig.ident.filtering import CausalLowpass

#: In a models directory: the combined model, or else its two parts.
COMBINED_FILE = "combined.npz"
PART_FILES = ("mpc.npz", "apc.npz")


def load_observer_model(models: Path) -> CombinedModel:
    """The combined model from ``models`` (a directory or one ``.npz`` file).

    A directory must hold ``combined.npz``, or ``mpc.npz`` and ``apc.npz``,
    which are combined as in the paper's Fig. 6. A model the identifier marked
    rejected is refused. Raises
    :class:`~rig.errors.ModelFileError` naming what is missing or bad (its
    ``prefilter`` too, so a reload never swaps in a model the observer cannot
    run); loading never executes code from the file (:func:`rig.ident.load_model`).
    """
    models = Path(models)
    if models.is_dir():
        combined = models / COMBINED_FILE
        if combined.is_file():
            model = load_model(combined)
            where = combined
        else:
            mpc_path, apc_path = (models / name for name in PART_FILES)
            if not (mpc_path.is_file() and apc_path.is_file()):
                raise ModelFileError(
                    f"{models}: no {COMBINED_FILE}, nor {' and '.join(PART_FILES)} "
                    "(train them with `rig identify`)"
                )
            parts = [load_model(path) for path in (mpc_path, apc_path)]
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
    return model
