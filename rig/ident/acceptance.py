"""The quality gate: acceptance checks every identified network must pass before it is saved.

The checks use the training data only, never a validation set:

``settles``
    its free run settles at inputs held at quantiles of the training inputs, from the lowest
    and the highest training output (:func:`rig.ident.train.settles_at_held_inputs`);
``held_out_fit``
    its free-run fit on the training record's held-out segment (the last ``val_fraction``
    that training held out for early stopping; the whole record when nothing was held out)
    reaches :data:`rig.ident.recipe.ACCEPT_FIT_PERCENT`.

A network that fails is not saved unless the user asks to keep rejects; then its model file
carries ``"rejected": {"check": ..., "reason": ...}`` in its header's meta.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rig.errors import RigError
from rig.ident.metrics import ErrorMetrics
from rig.ident.narx import NarxModel
from rig.ident.recipe import ACCEPT_FIT_PERCENT
from rig.ident.train import settles_at_held_inputs

CHECKS = ("settles", "held_out_fit")


class QualityGateError(RigError):
    """An identified model failed an acceptance check (nothing was written unless asked)."""

    exit_code = 1


@dataclass(frozen=True)
class Rejection:
    """Why a network was rejected: the check (one of :data:`CHECKS`) and a one-line reason."""

    check: str
    reason: str

    def as_header(self) -> dict[str, str]:
        """The ``"rejected"`` entry of a model file's header."""
        return {"check": self.check, "reason": self.reason}


def held_out_segment(n: int, val_fraction: float) -> slice:
    """The samples of an ``n``-sample training record that training held out (see train._split)."""
    n_val = round(n * val_fraction)
    return slice(n - n_val, n) if n_val > 0 else slice(0, n)


def check_network(
    model: NarxModel,
    u: np.ndarray,
    y: np.ndarray,
    val_fraction: float,
    floor_percent: float = ACCEPT_FIT_PERCENT,
) -> Rejection | None:
    """``None`` when ``model`` (trained on ``u``, ``y``) passes every check, else the failure."""
    if not settles_at_held_inputs(model, u, y):
        return Rejection("settles", "its free run does not settle at held inputs")
    part = held_out_segment(len(y), val_fraction)
    u_seg, y_seg = np.asarray(u)[part], np.asarray(y)[part]
    fit = ErrorMetrics.of(y_seg, model.simulate(u_seg, y_seg), model.n0).fit_percent
    where = (
        f"the held-out last {100 * val_fraction:g} % of its training record"
        if part.start > 0
        else "its training record"
    )
    if not math.isfinite(fit) or fit < floor_percent:
        return Rejection(
            "held_out_fit",
            f"its free-run fit on {where} is {fit:.1f} %, below the {floor_percent:g} % floor",
        )
    return None
