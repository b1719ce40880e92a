"""The training recipe: the settings every model kind is trained with by default.

The values were chosen by measurement on the default plant; docs/benchmarks.md
("Identification of the default plant") records what the alternatives gave.
"""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING

from rig.errors import ConfigError
from rig.profiles.presets import ENVELOPE_TRAINING, PAPER_TRAINING
from rig.vocab import ModelKind

#: Oil temperature of the campaign when none is given (the plant's default), deg C.
DEFAULT_OIL_TEMP_C = 40.0

if TYPE_CHECKING:  # training loads torch; the CLI reads the defaults below without it
    from rig.ident.train import TrainConfig

#: Paper defaults for the delays (Sec. 4), output / input: MPC 10 / 9, APC 9 / 8.
PAPER_DELAYS: dict[str, tuple[int, int]] = {ModelKind.MPC: (10, 9), ModelKind.APC: (9, 8)}
#: Free runs are limited to the training pressure range widened by this share of its span
#: (every model, baselines too): the pressure cannot leave what supply and tank allow.
LIMIT_MARGIN = 0.05
#: Weight of the one-step objective stacked with the free-run one: it keeps one-step predictions
#: good without biasing the free run.
ONE_STEP_WEIGHT: dict[str, float] = {
    ModelKind.MPC: 0.1,
    ModelKind.APC: 0.5,
    ModelKind.COMBINED: 0.5,
}
#: The coupled part (inputs PCSV and SOL duty): the APC delays, 8 hidden units, and only 3
#: one-step LM iterations before the free-run stages, because a network trained fully one step
#: ahead on zero-phase filtered data runs away in free run and the validation-stopped free-run
#: stages never leave it. It starts from the trained APC network (rig.ident.warmstart).
COUPLED_DELAYS = (9, 8)
COUPLED_HIDDEN = (8,)
COUPLED_ONE_STEP_ITER = 3
#: MPC and APC: up to this many seeded restarts, stopping at the first whose held-out free-run
#: fit reaches ACCEPT_FIT_PERCENT: a restart can run away in free run, and further restarts of
#: a network that simulates cost as much again without winning.
RESTARTS = 3
ACCEPT_FIT_PERCENT = 50.0

#: The recipes: ``paper`` is the recipe the paper reproduction was tuned with on the default
#: unit at 40 C, on the paper's training sets, unchanged (the shipped models); ``robust``
#: is made for units and oil temperatures it was not tuned on (docs/benchmarks.md,
#: "Identification across units and oil temperatures" has what each gives).
PAPER, ROBUST = "paper", "robust"
#: The model classes ``rig identify --model-class`` trains (rig.ident.train.MODEL_CLASSES; here
#: so that the CLI reads them without loading torch).
MODEL_CLASSES = ("narx", "ss")
RECIPES = (PAPER, ROBUST)
#: What ``rig identify`` (and every caller that names no recipe) trains with: the recipe made
#: for units and oil temperatures nobody tuned it on.
DEFAULT_RECIPE = ROBUST
#: Robust recipe: every network trains on the paper's training set of its kind and the APRBS
#: set that covers the operating envelope (rig.profiles.presets), as one problem.
#: Robust recipe, MPC and APC: a 3-iteration one-step stage (a network trained fully one step
#: ahead on zero-phase filtered data extrapolates, and on other units runs away in free run
#: where the free-run stages cannot bring it back); the free-run stages as in the paper
#: recipe (longer ones, 60-80 iterations with patience 25, fitted better and left limit
#: cycles at held inputs).
ROBUST_ONE_STEP_ITER = 3
#: Robust recipe: further restarts until one that settles reaches this held-out free-run fit
#: (%); the best that settles is kept, selected on the training records' held-out segments.
ROBUST_RESTART_FIT_PERCENT = 90.0
#: Robust recipe, the coupled part: 16 input taps (160 ms) instead of 8. With both duties
#: moving it must infer the supply pressure, whose MPC dynamics span 10 output lags, from the
#: PCSV history alone; on the training records' held-out segments the longer taps lowered the
#: criterion in every case tried (docs/benchmarks.md, "Training speed and the coupled part").
ROBUST_COUPLED_DELAYS = (9, 16)
#: Robust recipe, the coupled part: up to this many warm starts (the APC network, its added
#: weights drawn anew each time), stopping at the first that settles and reaches
#: ACCEPT_FIT_PERCENT; the first is the one start the paper recipe has, so a network that
#: settles costs and gives what it did, and one that does not no longer fails the gate alone.
ROBUST_COUPLED_RESTARTS = 3

#: The neural state-space class (``model_class="ss"``, rig.ident.statespace) in either recipe:
#: its encoder's delay lines, states, encoder and state-network units, the one-step LM stage
#: of the encoder and output map, and the free-run window horizons (chosen on the training
#: records' held-out segments; docs/benchmarks.md, "Neural state-space models").
SS_DELAYS = (4, 3)
SS_STATES = 4
SS_ENCODER_HIDDEN = 4
SS_HIDDEN = (8,)
SS_ONE_STEP_ITER = 20
SS_HORIZONS = (100,)
SS_SIM_ITER = 30
#: ``rig identify --csv --model-class ss``: the weight of the encoder's one-step residuals
#: stacked with the free-run windows (0.1, as chosen on Cascaded Tanks' Est folds).
SS_TABLE_ONE_STEP_WEIGHT = 0.1


def ss_settings() -> dict:
    """The :class:`TrainConfig` fields the ``ss`` class changes from a recipe's NARX settings."""
    return {
        "model_class": MODEL_CLASSES[1],
        "na": SS_DELAYS[0],
        "nb": SS_DELAYS[1],
        "state_size": SS_STATES,
        "encoder_hidden": SS_ENCODER_HIDDEN,
        "hidden": SS_HIDDEN,
        "max_iter": SS_ONE_STEP_ITER,
        "horizons": SS_HORIZONS,
        "sim_max_iter": SS_SIM_ITER,
        "restarts": RESTARTS,
        "mode": "simulation",
    }


def default_config(kind: str, recipe: str = DEFAULT_RECIPE, **overrides) -> TrainConfig:
    """The recipe's training settings for a model kind (``mpc``, ``apc``, ``combined``).

    ``overrides`` replace fields of the result. The coupled part (``combined``) starts from
    the trained APC network (once in the paper recipe, up to :data:`ROBUST_COUPLED_RESTARTS`
    times in the robust one), with its short one-step stage unless ``mode="one_step"``.
    ``recipe`` is one of :data:`RECIPES`. ``model_class="ss"`` trains a neural state-space model
    instead (:func:`ss_settings` over the recipe's training sets, checks and weights; the coupled
    part then has its own random restarts, no warm start).
    """
    from rig.ident.train import TrainConfig

    if recipe not in RECIPES:
        raise ConfigError(f"no training recipe {recipe!r} (recipes: {', '.join(RECIPES)})")
    if kind not in ONE_STEP_WEIGHT:
        raise ConfigError(
            f"no training defaults for model kind {kind!r} (kinds: {', '.join(ONE_STEP_WEIGHT)})"
        )
    coupled = kind == ModelKind.COMBINED
    na, nb = COUPLED_DELAYS if coupled else PAPER_DELAYS[kind]
    hidden: tuple[int, ...] = (6,)
    max_iter = 40
    if coupled:
        hidden = COUPLED_HIDDEN
        max_iter = max_iter if overrides.get("mode") == "one_step" else COUPLED_ONE_STEP_ITER
    base = TrainConfig(
        na=na,
        nb=nb,
        nk=1,
        hidden=hidden,
        restarts=1 if coupled else RESTARTS,
        accept_fit_percent=ACCEPT_FIT_PERCENT,
        mode="simulation",
        max_iter=max_iter,
        sim_max_iter=30,
        horizons=(50, 200, 1000),
        patience=8,
        val_fraction=0.2,
        one_step_weight=ONE_STEP_WEIGHT[kind],
        training_sets=(PAPER_TRAINING[kind],),
    )
    if recipe == ROBUST:
        one_step_only = overrides.get("mode") == "one_step"
        base = replace(
            base,
            max_iter=base.max_iter if coupled or one_step_only else ROBUST_ONE_STEP_ITER,
            na=ROBUST_COUPLED_DELAYS[0] if coupled else base.na,
            nb=ROBUST_COUPLED_DELAYS[1] if coupled else base.nb,
            restarts=ROBUST_COUPLED_RESTARTS if coupled else base.restarts,
            accept_fit_percent=ACCEPT_FIT_PERCENT if coupled else ROBUST_RESTART_FIT_PERCENT,
            unique_steady_state=True,
            training_sets=(PAPER_TRAINING[kind], ENVELOPE_TRAINING[kind]),
        )
    if overrides.get("model_class") == MODEL_CLASSES[1]:
        base = replace(base, **ss_settings())
    return replace(base, **overrides)


def table_config(
    na: int,
    nb: int,
    hidden: tuple[int, ...] | None = None,
    restarts: int | None = None,
    **overrides,
) -> TrainConfig:
    """Settings for one network on a plain table (``rig identify --csv``): 3 hidden units,
    3 restarts (with ``model_class="ss"``, its one-step weight :data:`SS_TABLE_ONE_STEP_WEIGHT`).

    Every sample trains (no held-out share): public benchmarks bring their own validation set.
    """
    from rig.ident.train import TrainConfig

    base = TrainConfig(
        na=na,
        nb=nb,
        nk=1,
        hidden=tuple(hidden or (3,)),
        restarts=restarts or 3,
        horizons=(50, 200, 1000),
        sim_max_iter=100,
        val_fraction=0.0,
    )
    if overrides.get("model_class") == MODEL_CLASSES[1]:
        # The free-run windows constrain the encoder only at their starts: its one-step
        # residuals at every sample keep it the state estimator one-step prediction uses.
        base = replace(base, one_step_weight=SS_TABLE_ONE_STEP_WEIGHT)
    return replace(base, **overrides)
