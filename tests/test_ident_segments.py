"""Multi-segment training: one problem over several records, with no false joins between them."""

import numpy as np
import pytest

from rig.ident.delays import DelayStructure, Normalisation
from rig.ident.narx import NarxModel
from rig.ident.train import TrainConfig, train_narx, train_narx_segments
from rig.vocab import STEP_S, ModelKind

S = DelayStructure(2, 1, 1, 1)
HIDDEN = 3


@pytest.fixture(scope="module")
def teacher():
    """A NARX network in raw units (identity normalisation) that generates the records."""
    rng = np.random.default_rng(11)
    W1 = rng.normal(0.0, 0.6, (HIDDEN, S.d))
    W1[:, : S.na] *= 0.5  # a stable recursion
    theta = np.concatenate([W1.reshape(-1), rng.normal(0, 0.3, HIDDEN), rng.normal(0, 1, HIDDEN)])
    identity = Normalisation(np.array([0.0]), np.array([1.0]), 0.0, 1.0)
    return NarxModel.from_theta(np.append(theta, 0.2), HIDDEN, S, identity, STEP_S, None)


def _segments(teacher, lengths=(300, 260)):
    """Records of the teacher, each from its own initial outputs (a jump between them)."""
    rng = np.random.default_rng(5)
    out = []
    for i, n in enumerate(lengths):
        u = rng.uniform(-1.0, 1.0, n)
        out.append((u, teacher.simulate(u, np.full(S.n0, 3.0 * (-1) ** i))))
    return out


def _teacher_start(teacher):
    """The teacher's weights re-expressed in the normalisation training fits (an exact start)."""

    def init(norm, structure, hidden, rng):
        scale = np.concatenate([np.full(S.na, norm.y_std), np.full(S.n_taps, norm.u_std[0])])
        shift = np.concatenate([np.full(S.na, norm.y_mean), np.full(S.n_taps, norm.u_mean[0])])
        W1 = teacher.W1 * scale
        b1 = teacher.b1 + teacher.W1 @ shift
        w2 = teacher.w2 / norm.y_std
        b2 = (teacher.b2 - norm.y_mean) / norm.y_std
        return np.concatenate([W1.reshape(-1), b1, w2, [b2]])

    return init


CFG = TrainConfig(
    na=S.na,
    nb=S.nb,
    nk=1,
    hidden=(HIDDEN,),
    restarts=1,
    mode="one_step",
    max_iter=5,
    val_fraction=0.0,
    progress=False,
)


def test_no_regressor_crosses_from_one_segment_into_the_next(teacher):
    """Started at the generating network, segment training has nothing to correct; the same data
    joined end to end into one record do (the rows across the joint mix two records)."""
    segments = _segments(teacher)
    init = _teacher_start(teacher)
    joint = train_narx_segments(segments, CFG, init=init)
    assert joint.meta["criterion_rmse"] < 1e-9
    assert joint.meta["n_train"] == sum(len(y) for _, y in segments)
    u = np.concatenate([u for u, _ in segments])
    y = np.concatenate([y for _, y in segments])
    glued = train_narx(u, y, CFG, init=init)
    assert glued.meta["criterion_rmse"] > 1e-3


def test_free_runs_start_from_each_segments_outputs(teacher):
    """In simulation mode too the teacher is exact: every free-run window of every segment starts
    from that segment's measured outputs, none runs across a joint."""
    segments = _segments(teacher)
    cfg = TrainConfig(**{**CFG.__dict__, "mode": "simulation", "horizons": (40, 1000)})
    cfg.sim_max_iter = 3
    model = train_narx_segments(segments, cfg, init=_teacher_start(teacher))
    assert model.meta["criterion_rmse"] < 1e-9


def test_one_segment_is_train_narx(teacher):
    (u, y), _ = _segments(teacher)
    cfg = TrainConfig(**{**CFG.__dict__, "val_fraction": 0.2, "hidden": (2,), "seed": 3})
    a = train_narx(u, y, cfg)
    b = train_narx_segments([(u, y)], cfg)
    np.testing.assert_array_equal(a.theta, b.theta)


def test_identify_trains_one_kind_on_several_records_at_once(teacher):
    """`identify` trains each kind on every record of its training set (several logs, several
    oil temperatures) as one problem: the engine's segments, nothing joined."""
    from rig.ident.dataset import record_from_arrays
    from rig.ident.pipeline import identify, training_range, training_records
    from rig.ident.recipe import default_config
    from rig.vocab import ModelKind, PresetName, RecordKind

    (u1, y1), (u2, y2) = _segments(teacher)
    sol = lambda u: 60.0 + 30.0 * u  # noqa: E731
    records = []
    for (u, y), temp in (((u1, y1), -20.0), ((u2, y2), 90.0)):
        rec = record_from_arrays(
            f"{PresetName.APC_ID}@{temp:g}C", np.full(len(u), 10.0), sol(u), y, cutoff_hz=None
        )
        rec.meta["oil_temp_c"] = temp
        records.append(rec)
    n = 200
    mpc = record_from_arrays(
        PresetName.MPC_ID,
        15 + 5 * np.sin(np.arange(n) / 9),
        np.full(n, 100.0),
        np.sin(np.arange(n) / 9),
    )
    validation = record_from_arrays(PresetName.APC_SLOW, np.full(len(u1), 10.0), sol(u1), y1)
    assert [r.name for r in training_records([mpc, *records, validation])[RecordKind.APC]] == [
        r.name for r in records
    ]
    fast = {"na": 2, "nb": 1, "hidden": (HIDDEN,), "mode": "one_step", "max_iter": 5}
    configs = {
        kind: default_config(kind, recipe="paper", progress=False, **fast) for kind in ModelKind
    }
    result = identify([mpc, *records, validation], configs, baselines=False)
    apc = result.models[RecordKind.APC]["rnn"]
    assert apc.meta["trained_on"] == "apc-id@-20C, apc-id@90C"
    assert apc.meta["oil_temps_c"] == [-20.0, 90.0]
    assert apc.meta["n_train"] == len(y1) + len(y2)
    cfg = default_config(
        ModelKind.APC,
        recipe="paper",
        progress=False,
        output_limits=training_range(np.concatenate([records[0].p_eff, records[1].p_eff])),
        **fast,
    )
    alone = train_narx_segments([(r.inputs(RecordKind.APC), r.p_eff) for r in records], cfg)
    np.testing.assert_array_equal(apc.theta, alone.theta)
    assert "apc-slow" in result.metrics


def test_each_recipe_trains_on_its_own_sets_and_a_missing_one_is_a_clear_error():
    """The paper recipe trains on the paper's sets only, the robust one also on the APRBS
    envelope sets; logs that lack a set the recipe trains on are refused in one line."""
    from rig.errors import ConfigError
    from rig.ident.dataset import record_from_arrays
    from rig.ident.pipeline import training_records
    from rig.ident.recipe import default_config
    from rig.vocab import ModelKind, PresetName, RecordKind

    n = 300
    wave = np.sin(np.arange(n) / 7)

    def rec(name, pcsv, sol):
        return record_from_arrays(str(name), pcsv, sol, wave, cutoff_hz=None)

    held_sol, held_pcsv = np.full(n, 100.0), np.full(n, 10.0)
    moving = 20 + 5 * wave
    records = [
        rec(PresetName.MPC_ID, moving, held_sol),
        rec(PresetName.APC_ID, held_pcsv, 60 + 20 * wave),
        rec(PresetName.COMBINED_ID, moving, 60 + 20 * wave),
        rec(PresetName.APRBS_MPC_ID, moving, held_sol),
        rec(f"{PresetName.APRBS_APC_ID}@90C", held_pcsv, 60 + 20 * wave),
        rec(PresetName.APRBS_ID, moving, 60 + 20 * wave),
        rec(PresetName.COMBINED, moving, 60 + 20 * wave),
    ]

    def chosen(recipe, recs):
        configs = {kind: default_config(kind, recipe=recipe) for kind in ModelKind}
        return {k: [r.name for r in v] for k, v in training_records(recs, configs).items()}

    assert chosen("paper", records) == {
        RecordKind.MPC: ["mpc-id"],
        RecordKind.APC: ["apc-id"],
        RecordKind.COMBINED: ["combined-id"],
    }
    assert chosen("robust", records) == {
        RecordKind.MPC: ["mpc-id", "aprbs-mpc-id"],
        RecordKind.APC: ["apc-id", "aprbs-apc-id@90C"],
        RecordKind.COMBINED: ["combined-id", "aprbs-id"],
    }
    without = [r for r in records if r.preset != PresetName.APRBS_APC_ID]
    with pytest.raises(
        ConfigError, match=r"APC network trains on apc-id, aprbs-apc-id.*no aprbs-apc-id"
    ):
        chosen("robust", without)
    assert chosen("paper", without)[RecordKind.APC] == ["apc-id"]


def test_the_robust_coupled_part_restarts_only_until_a_warm_start_settles():
    from rig.ident.recipe import (
        ACCEPT_FIT_PERCENT,
        ROBUST_COUPLED_RESTARTS,
        ROBUST_RESTART_FIT_PERCENT,
        default_config,
    )

    paper, robust = (default_config(ModelKind.COMBINED, recipe=r) for r in ("paper", "robust"))
    assert paper.restarts == 1
    assert robust.restarts == ROBUST_COUPLED_RESTARTS > 1
    assert robust.accept_fit_percent == ACCEPT_FIT_PERCENT < ROBUST_RESTART_FIT_PERCENT
    apc = default_config(ModelKind.APC, recipe="robust")
    assert apc.accept_fit_percent == ROBUST_RESTART_FIT_PERCENT
