"""The quality gate: acceptance checks every identified network must pass before it is saved.

The checks use the training data only, never a validation set:

``settles``
    its free run settles at inputs held at quantiles of the training inputs, from the lowest
    and the highest training output (:func:`rig.ident.train.settles_at_held_inputs`);
``unique_steady_state`` (when its training asked for it, ``TrainConfig.unique_steady_state``)
    from both ends it settles at the same level at every one of those held inputs: no spurious
    second fixed point;
``held_out_fit``
    its free-run fit on the training record's held-out segment (the last ``val_fraction``
    that training held out for early stopping; the whole record when nothing was held out)
    reaches :data:`rig.ident.recipe.ACCEPT_FIT_PERCENT`.

A network that fails is not saved unless the user asks to keep rejects; then its model file
carries ``"rejected": {"check": ..., "reason": ...}`` in its header
(:class:`rig.ident.modelfile.Rejection`), and loading it needs ``allow_rejected``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from rig.errors import RigError
from rig.ident.delays import DelayModel
from rig.ident.metrics import ErrorMetrics
from rig.ident.modelfile import Rejection
from rig.ident.recipe import ACCEPT_FIT_PERCENT
from rig.ident.train import settles_at_held_inputs
from rig.vocab import ModelKind

CHECKS = ("settles", "unique_steady_state", "held_out_fit")


class QualityGateError(RigError):
    """An identified model failed an acceptance check (nothing was written unless asked)."""

    exit_code = 1


def held_out_segment(n: int, val_fraction: float) -> slice:
    """The samples of an ``n``-sample training record that training held out (see train._split)."""
    n_val = round(n * val_fraction)
    return slice(n - n_val, n) if n_val > 0 else slice(0, n)


def check_network(
    model: DelayModel,
    u: np.ndarray,
    y: np.ndarray,
    val_fraction: float,
    floor_percent: float = ACCEPT_FIT_PERCENT,
    unique: bool = False,
) -> Rejection | None:
    """``None`` when ``model`` (trained on ``u``, ``y``) passes every check, else the failure.

    ``unique`` adds the ``unique_steady_state`` check."""
    return check_segments(model, [(u, y)], val_fraction, floor_percent, unique)


def check_segments(
    model: DelayModel,
    segments: Sequence[tuple[np.ndarray, np.ndarray]],
    val_fraction: float,
    floor_percent: float = ACCEPT_FIT_PERCENT,
    unique: bool = False,
) -> Rejection | None:
    """:func:`check_network` for a model trained on several records or segments ``(u, y)``.

    It must settle over the inputs and outputs of all of them, and reach the floor on each
    one's held-out segment (the failure names the worst).
    """
    u_all = np.concatenate([np.asarray(u, dtype=float).reshape(len(y), -1) for u, y in segments])
    y_all = np.concatenate([np.asarray(y, dtype=float) for _, y in segments])
    if not settles_at_held_inputs(model, u_all, y_all):
        return Rejection("settles", "its free run does not settle at held inputs")
    if unique and not settles_at_held_inputs(model, u_all, y_all, unique=True):
        return Rejection(
            "unique_steady_state",
            "its free run settles at different levels from the lowest and the highest output "
            "at a held input (a spurious fixed point)",
        )
    worst: tuple[float, int, bool] | None = None
    for i, (u, y) in enumerate(segments):
        part = held_out_segment(len(y), val_fraction)
        u_seg, y_seg = np.asarray(u)[part], np.asarray(y)[part]
        fit = ErrorMetrics.of(y_seg, model.simulate(u_seg, y_seg), model.n0).fit_percent
        fit = fit if math.isfinite(fit) else -math.inf
        if worst is None or fit < worst[0]:
            worst = (fit, i, part.start > 0)
    assert worst is not None, "at least one training segment"
    fit, i, held = worst
    record = "record" if len(segments) == 1 else f"record {i + 1} of {len(segments)}"
    where = (
        f"the held-out last {100 * val_fraction:g} % of its training {record}"
        if held
        else f"its training {record}"
    )
    if fit < floor_percent:
        return Rejection(
            "held_out_fit",
            f"its free-run fit on {where} is {fit:.1f} %, below the {floor_percent:g} % floor",
        )
    return None


#: What each gated network is called in messages: kind -> (name, model file).
GATED: dict[str, tuple[str, str]] = {
    "rnn": ("the RNN", "model.npz"),
    ModelKind.MPC: ("the MPC RNN", "mpc.npz"),
    ModelKind.APC: ("the APC RNN", "apc.npz"),
    ModelKind.COMBINED: ("the combined RNN's coupled part", "combined.npz"),
}


def gate_error(rejected: dict[str, Rejection], kept: bool) -> QualityGateError:
    """One line naming each rejected network (kinds of :data:`GATED`), its file and its check."""
    parts = [
        f"{GATED[kind][0]} ({GATED[kind][1]}) failed the {r.check!r} check: {r.reason}"
        for kind, r in rejected.items()
    ]
    tail = (
        "; written marked rejected (--keep-rejects)"
        if kept
        else "; no model written (--keep-rejects writes them marked rejected)"
    )
    return QualityGateError("; ".join(parts) + tail)
