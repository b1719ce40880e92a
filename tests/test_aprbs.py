"""APRBS excitation: dwell bounds and distribution, amplitudes, reproducibility, the duty grid."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rig.errors import ProfileError
from rig.profiles import PCSV_RANGE, PRESETS, SOL_RANGE
from rig.profiles.aprbs import (
    OPTIONS,
    aprbs_profile,
    check_options,
    dwell_steps,
    waveform,
)
from rig.vocab import STEP_S


def runs(x: np.ndarray) -> np.ndarray:
    """Lengths of the runs of equal consecutive values."""
    edges = np.flatnonzero(np.diff(x) != 0) + 1
    return np.diff(np.r_[0, edges, len(x)])


def on_grid(duty: np.ndarray) -> bool:
    return bool(np.array_equal(duty, np.rint(duty / 0.01) * 0.01))


@pytest.mark.parametrize("distribution", ["log", "uniform"])
def test_dwells_stay_in_bounds_and_fill_the_record(distribution):
    rng = np.random.default_rng(4)
    lengths = dwell_steps(50_000, rng, (0.02, 2.0), distribution)
    assert lengths.sum() == 50_000
    assert lengths[:-1].min() >= 2 and lengths.max() <= 200
    assert 1 <= lengths[-1] <= 200  # only the last is cut by the end of the record


def test_log_uniform_dwells_put_equal_shares_in_each_decade_and_uniform_ones_do_not():
    log = dwell_steps(400_000, np.random.default_rng(1), (0.02, 2.0), "log")[:-1]
    # 2..200 steps span two decades: half the dwells below the geometric middle (20 steps)
    assert np.mean(log < 20) == pytest.approx(0.5, abs=0.03)
    uniform = dwell_steps(400_000, np.random.default_rng(1), (0.02, 2.0), "uniform")[:-1]
    assert np.mean(uniform < 20) == pytest.approx(18 / 199, abs=0.02)
    assert uniform.mean() == pytest.approx(101, rel=0.03)


def test_levels_cover_the_range_and_every_held_run_lasts_the_shortest_dwell():
    profile = aprbs_profile(duration=120, seed=11, pcsv_range=(10, 30), sol_range=(20, 100))
    for duty, (lo, hi) in ((profile.pcsv_duty, (10, 30)), (profile.sol_duty, (20, 100))):
        assert duty.min() >= lo and duty.max() <= hi
        assert duty.min() < lo + 0.03 * (hi - lo) and duty.max() > hi - 0.03 * (hi - lo)
        assert runs(duty)[:-1].min() >= 2  # 20 ms
        # uniform amplitudes: each quarter of the range holds about a quarter of the levels
        levels = duty[np.r_[0, np.flatnonzero(np.diff(duty) != 0) + 1]]
        quarters = np.histogram(levels, bins=4, range=(lo, hi))[0] / len(levels)
        assert np.all(np.abs(quarters - 0.25) < 0.08)
    # the two duties switch independently
    assert not np.array_equal(np.diff(profile.pcsv_duty) != 0, np.diff(profile.sol_duty) != 0)


def test_dwell_option_bounds_the_runs():
    profile = aprbs_profile(duration=60, seed=2, sol_range=(20, 100), pcsv=10, dwell=(0.5, 1.0))
    lengths = runs(profile.sol_duty)
    assert lengths[:-1].min() >= 50
    assert set(profile.pcsv_duty) == {10.0}


def test_reproducible_by_seed_and_on_the_grid():
    a = aprbs_profile(duration=20, seed=5, pcsv_range=(10, 30), sol_range=(20, 100), mix=(2, 1, 1))
    b = aprbs_profile(duration=20, seed=5, pcsv_range=(10, 30), sol_range=(20, 100), mix=(2, 1, 1))
    c = aprbs_profile(duration=20, seed=6, pcsv_range=(10, 30), sol_range=(20, 100), mix=(2, 1, 1))
    np.testing.assert_array_equal(a.pcsv_duty, b.pcsv_duty)
    np.testing.assert_array_equal(a.sol_duty, b.sol_duty)
    assert not np.array_equal(a.sol_duty, c.sol_duty)
    assert len(a) == 2000
    np.testing.assert_allclose(a.t, STEP_S * np.arange(2000), atol=1e-12)
    assert on_grid(a.pcsv_duty) and on_grid(a.sol_duty)
    assert a.meta["seed"] == 5 and a.meta["type"] == "aprbs"
    json.dumps(a.meta)


def test_drawn_seed_is_recorded_and_reproduces_the_profile():
    a = aprbs_profile(duration=5, sol_range=(20, 100))
    b = aprbs_profile(duration=5, seed=a.meta["seed"], sol_range=(20, 100))
    np.testing.assert_array_equal(a.sol_duty, b.sol_duty)


def test_mixed_segments_hold_multisine_and_ramp_pieces():
    profile = aprbs_profile(duration=60, seed=3, sol_range=(20, 100), mix=(1, 1, 1), segment=5)
    kinds = profile.meta["sol_segments"]
    assert len(kinds) == 12 and set(kinds) == {"aprbs", "multisine", "ramp"}
    for k, kind in enumerate(kinds):
        piece = profile.sol_duty[500 * k : 500 * (k + 1)]
        steps = np.abs(np.diff(piece))
        if kind == "ramp":  # linear: constant steps (up to the 0.01 % grid)
            assert np.ptp(steps) <= 0.011
        elif kind == "multisine":  # smooth: many distinct values, no long holds
            assert len(np.unique(piece)) > 100


def test_same_draws_as_the_builder_would_make():
    """PCSV drawn before SOL from one generator, as rig.profiles.builder does for its types."""
    opts = dict(OPTIONS)
    check_options(opts)
    rng = np.random.default_rng(9)
    pcsv = 10 + 20 * waveform(1000, rng, opts)[0]
    sol = 20 + 80 * waveform(1000, rng, opts)[0]
    profile = aprbs_profile(duration=10, seed=9, pcsv_range=(10, 30), sol_range=(20, 100))
    np.testing.assert_allclose(profile.pcsv_duty, pcsv, atol=0.005 + 1e-9)
    np.testing.assert_allclose(profile.sol_duty, sol, atol=0.005 + 1e-9)


@pytest.mark.parametrize(
    "options, message",
    [
        ({"dwell": (0.005, 1.0)}, "dwell"),
        ({"dwell": (2.0, 1.0)}, "dwell"),
        ({"dwell": "x"}, "dwell"),
        ({"dwell_dist": "normal"}, "dwell_dist"),
        ({"mix": (1, 1)}, "mix"),
        ({"mix": (0, 0, 0)}, "mix"),
        ({"mix": (1, -1, 0)}, "mix"),
        ({"segment": 0.0}, "segment"),
        ({"band": 3}, "no option band"),
        ({"sol_range": (50, 20)}, "sol_range"),
        ({"sol": 30, "sol_range": (20, 100)}, "either sol"),
        ({"seed": -1}, "seed"),
    ],
)
def test_bad_options_are_one_clear_error(options, message):
    with pytest.raises(ProfileError, match=message):
        aprbs_profile(duration=2, **options)


def test_envelope_presets_are_training_sets_with_their_own_seeds_and_a_rest_lead_in():
    from rig.profiles import build_profile
    from rig.profiles.presets import ENVELOPE_REST_S, ENVELOPE_TRAINING, TRAINING_PRESETS

    seeds = [p.seed for p in PRESETS.values() if p.seed is not None]
    assert len(set(seeds)) == len(seeds)
    for kind, name in ENVELOPE_TRAINING.items():
        preset = PRESETS[name]
        assert name in TRAINING_PRESETS and preset.kind == kind and preset.type == "aprbs"
        profile = build_profile(name)
        rest = round(ENVELOPE_REST_S / 0.01)
        assert len(profile) == 12000
        for duty, (lo, _hi) in (("pcsv_duty", PCSV_RANGE), ("sol_duty", SOL_RANGE)):
            values = getattr(profile, duty)
            if np.ptp(values) > 0:  # a varying duty: at its low end, then over its range
                assert np.all(values[:rest] == lo) and np.ptp(values[rest:]) > 0.5 * (_hi - lo)


def test_rest_lead_in_keeps_the_sequence_of_a_record_without_one():
    plain = aprbs_profile(duration=20, seed=4, sol_range=SOL_RANGE, pcsv=10.0)
    rested = aprbs_profile(duration=20, seed=4, sol_range=SOL_RANGE, pcsv=10.0, rest=0.0)
    assert np.array_equal(plain.sol_duty, rested.sol_duty)
    lead = aprbs_profile(duration=20, seed=4, sol_range=SOL_RANGE, pcsv=10.0, rest=1.5)
    assert np.all(lead.sol_duty[:150] == SOL_RANGE[0]) and len(lead) == len(plain)
    with pytest.raises(ProfileError, match="rest"):
        aprbs_profile(duration=2, rest=-1)


def test_rest_is_a_command_line_option_of_the_aprbs_type(tmp_path, capsys):
    from rig.cli import main

    out = tmp_path / "a.csv"
    args = ["simulate", "aprbs", "--sol", "20:100", "--pcsv", "10", "--duration", "3"]
    assert main([*args, "--rest", "1", "--no-noise", "-o", str(out)]) == 0
    sol = np.loadtxt(out, delimiter=",", skiprows=1, usecols=2)
    assert np.all(sol[:100] == SOL_RANGE[0]) and np.ptp(sol[100:]) > 0
    assert main([*args, "--rest", "-1", "-o", str(tmp_path / "b.csv")]) != 0
    assert (
        capsys.readouterr()
        .err.strip()
        .endswith("rest must be a non-negative number of seconds, got -1")
    )
