"""The generalization suite: unit draws, held-out seeds, family profiles, run_suite, coverage."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from rig import MODELS_DIR
from rig.errors import ConfigError
from rig.plant import load_params
from rig.plant.params import POSITIVE, RANGES
from rig.profiles import PCSV_RANGE, PRESETS, SOL_RANGE
from rig.suite import (
    FAMILIES,
    Family,
    SuiteRow,
    check_seeds,
    coverage_figure,
    coverage_fraction,
    draw_unit,
    run_suite,
    training_seeds,
    write_unit,
)
from rig.suite.families import FILL_HOLD, RELEASE, line_pressure_rule
from rig.suite.units import ABSOLUTE, RELATIVE, RELATIVE_BAND, band


def inside_documented_range(key: str, value: float) -> bool:
    return RANGES.get(key, POSITIVE).violation(value) is None


def test_unit_draws_are_reproducible_and_independent_of_the_other_units():
    assert dict(draw_unit(3).overrides) == dict(draw_unit(3).overrides)
    draw_unit(1), draw_unit(2)  # drawing others first changes nothing
    assert dict(draw_unit(3).overrides) == dict(draw_unit(3).overrides)
    assert dict(draw_unit(3).overrides) != dict(draw_unit(4).overrides)
    assert draw_unit(0).name == "default" and not draw_unit(0).overrides
    assert draw_unit(0).params.as_dict() == load_params().as_dict()


def test_band_is_inside_the_documented_ranges():
    nominal = load_params()
    limits = band(nominal)
    assert set(limits) == set(RELATIVE) | set(ABSOLUTE)
    for key, (lo, hi) in limits.items():
        assert lo < hi
        assert inside_documented_range(key, lo) and inside_documented_range(key, hi), key
        if key in RELATIVE:
            assert lo == pytest.approx(nominal[key] * (1 - RELATIVE_BAND))
            assert hi == pytest.approx(nominal[key] * (1 + RELATIVE_BAND))
    assert limits["oil.entrained_air_percent"] == (0.2, 2.0)


def test_drawn_units_are_inside_the_band_and_their_toml_loads(tmp_path):
    limits = band()
    for index in range(1, 21):
        unit = draw_unit(index)
        assert set(unit.overrides) == set(limits)
        for key, value in unit.overrides.items():
            lo, hi = limits[key]
            assert lo <= value <= hi, (index, key, value)
            assert inside_documented_range(key, value)
        path = write_unit(unit, tmp_path / f"{unit.name}.toml")
        assert load_params(path).as_dict() == unit.params.as_dict()
    values = np.array([draw_unit(i).overrides["apc.return_spring_preload_n"] for i in range(1, 41)])
    nominal = load_params()["apc.return_spring_preload_n"]
    assert values.min() < nominal * 0.97 and values.max() > nominal * 1.03  # spans the band


def test_bad_unit_index_is_refused():
    with pytest.raises(ConfigError, match="unit index"):
        draw_unit(-1)


def test_suite_seeds_are_disjoint_from_training_and_selection_seeds():
    reserved = training_seeds()
    for preset in PRESETS.values():
        if preset.seed is not None:
            assert preset.seed in reserved
    assert {7, 8, 9} <= set(reserved)  # the proposed APRBS identification presets
    for run_seed in range(10):
        for family in FAMILIES.values():
            assert family.seed + run_seed not in reserved
        check_seeds((f.name, f.seed + run_seed) for f in FAMILIES.values())
    with pytest.raises(ConfigError, match="seed 6 is the seed of training/selection preset"):
        check_seeds([("x", PRESETS["combined-id"].seed)])


def test_a_family_on_a_training_seed_is_refused_before_anything_runs(tmp_path):
    leaky = Family(
        "leaky", "multisine at the MPC training seed", 1, "combined", FAMILIES["walk"].make
    )
    with pytest.raises(ConfigError, match="leaky: seed 1"):
        run_suite(tmp_path / "no-models", units=1, temps=[40], families=[leaky], duration=2)
    with pytest.raises(ConfigError, match="leaky"):
        leaky.profile(2.0)


@pytest.mark.parametrize("name", list(FAMILIES))
def test_family_profiles_are_reproducible_on_the_grid_and_in_the_working_ranges(name):
    family = FAMILIES[name]
    a, b = family.profile(8.0), family.profile(8.0)
    np.testing.assert_array_equal(a.sol_duty, b.sol_duty)
    np.testing.assert_array_equal(a.pcsv_duty, b.pcsv_duty)
    assert len(a) == 800 and a.meta["seed"] == family.seed and a.meta["suite_family"] == name
    for duty, (lo, hi) in ((a.pcsv_duty, PCSV_RANGE), (a.sol_duty, SOL_RANGE)):
        assert duty.min() >= lo and duty.max() <= hi
        np.testing.assert_array_equal(duty, np.rint(duty / 0.01) * 0.01)
    json.dumps(a.meta)
    other = family.profile(8.0, run_seed=1)
    assert other.meta["seed"] == family.seed + 1


def test_chirps_hold_the_other_duty_and_speed_up():
    pcsv = FAMILIES["chirp-pcsv"].profile(30.0)
    assert set(pcsv.sol_duty) == {100.0}
    sol = FAMILIES["chirp-sol"].profile(30.0)
    assert set(sol.pcsv_duty) == {10.0}
    x = sol.sol_duty - 60.0
    crossings = np.flatnonzero(np.diff(np.sign(x)) != 0)
    early = np.sum(crossings < 1000)  # first 10 s: about 0.1-0.46 Hz
    late = np.sum(crossings >= 2000)  # last 10 s: about 2.2-10 Hz
    assert early < 15 and late > 80
    both = FAMILIES["chirp-both"].profile(30.0)
    assert np.ptp(both.pcsv_duty) > 19 and np.ptp(both.sol_duty) > 79


def test_shift_profile_has_fill_pulse_kiss_hold_ramp_hold_and_release():
    profile = FAMILIES["shift"].profile(30.0)
    sol, pcsv = profile.sol_duty, profile.pcsv_duty
    assert sol[0] == RELEASE and sol.min() == RELEASE
    assert sol.max() >= 95.0
    kiss = (sol >= FILL_HOLD[0]) & (sol <= FILL_HOLD[1])
    assert kiss.any()
    # PCSV follows the line-pressure rule: the highest line pressure (lowest PCSV) at the fill pulse
    assert pcsv[np.argmax(sol)] == pytest.approx(PCSV_RANGE[0], abs=0.01)
    assert np.all(pcsv <= line_pressure_rule(sol, 0.0) + 0.01)
    pulses = np.sum((sol[1:] >= 95.0) & (sol[:-1] == RELEASE))
    assert pulses >= 5  # a shift every 2-5 s


def test_run_suite_on_a_tiny_configuration_gives_finite_metrics_and_writes_tables(tmp_path):
    table = run_suite(MODELS_DIR, units=1, temps=[40.0], duration=3.0, out_dir=tmp_path / "suite")
    assert [row.family for row in table.rows] == list(FAMILIES)
    for row in table.rows:
        assert row.unit == "default" and row.oil_temp_c == 40.0 and row.steps == 300
        for value in (
            row.one_step_rmse,
            row.one_step_p99,
            row.one_step_max,
            row.free_run_rmse,
            row.free_run_fit,
            row.free_run_p99,
            row.free_run_max,
        ):
            assert math.isfinite(value)
        assert 0 < row.one_step_p99 <= row.one_step_max
        assert row.free_run_p99 <= row.free_run_max and row.free_run_fit < 100
    with open(tmp_path / "suite" / "suite.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert [r["family"] for r in rows] == list(FAMILIES)
    assert float(rows[0]["free_run_p99"]) == pytest.approx(table.rows[0].free_run_p99)
    document = json.loads((tmp_path / "suite" / "suite.json").read_text())
    assert document["bars"] == {"one_step_p99": 0.15, "free_run_fit": 92.0, "free_run_p99": 0.5}
    assert len(document["rows"]) == len(FAMILIES)
    spreads = table.spreads(("family",))
    assert set(spreads) == {(name,) for name in FAMILIES}
    text = table.markdown()
    assert all(f"| {name} |" in text for name in FAMILIES)


def test_run_suite_writes_each_drawn_unit_as_plant_params(tmp_path):
    table = run_suite(
        MODELS_DIR, units=[1], temps=[90], families=["walk"], duration=2.0, out_dir=tmp_path
    )
    (row,) = table.rows
    assert row.unit == "unit-01" and row.oil_temp_c == 90.0
    assert load_params(tmp_path / "units" / "unit-01.toml").as_dict() == (
        draw_unit(1).params.as_dict()
    )


def test_run_suite_refuses_bad_arguments():
    with pytest.raises(ConfigError, match="unknown suite family"):
        run_suite(MODELS_DIR, families=["nope"])
    with pytest.raises(ConfigError, match="suite seed"):
        run_suite(MODELS_DIR, seed=-2)
    with pytest.raises(ConfigError, match="oil temperature"):
        run_suite(MODELS_DIR, temps=[], families=["walk"])


def test_coverage_fraction_and_figure(tmp_path):
    grid = np.linspace(0, 1, 4000)
    training = {"low": {"pcsv_duty": 10 + 5 * grid, "sol_duty": 20 + 40 * grid, "p_eff": grid}}
    inside = {"pcsv_duty": 10 + 5 * grid[::7], "sol_duty": 20 + 40 * grid[::7], "p_eff": grid[::7]}
    outside = {"pcsv_duty": 25 + 5 * grid, "sol_duty": 90 + 10 * grid, "p_eff": grid}
    assert coverage_fraction(training, inside) == 1.0
    assert coverage_fraction(training, outside) == 0.0
    path = coverage_figure(training, {"inside": inside, "outside": outside}, tmp_path / "c.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size < 200_000


def test_benchmark_prints_the_spreads_against_the_bars_and_writes_tables(tmp_path, capsys):
    from benchmark_scripts import load_benchmark

    bench = load_benchmark("generalization")
    argv = ["--units", "1", "--temps", "40", "--families", "walk", "shift", "--duration", "2"]
    assert bench.main([*argv, "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "2 experiments of 2 s (2 families x 1 oil temperatures x 1 units)" in out
    assert "free-run fit >= 92 %" in out and "### By family x oil_temp_c" in out
    assert (tmp_path / "suite.csv").is_file() and (tmp_path / "suite.json").is_file()


def test_json_table_is_strict_json_with_null_for_a_non_finite_metric():
    from rig.suite.run import SuiteTable

    row = SuiteRow(
        "walk", 1601, 40.0, "default", 0, 300, 0.1, 0.1, 0.2, 0.1, float("nan"), 0.2, 0.3
    )
    document = json.loads(SuiteTable("m", 0, [row]).json_text())
    assert document["rows"][0]["free_run_fit"] is None and document["rows"][0]["passes"] is False


def test_suite_report_section_with_tables_and_coverage_of_the_campaign_records(tmp_path):
    from rig.ident.dataset import record_from_arrays
    from rig.plant import simulate
    from rig.suite import suite_report
    from rig.suite.families import preset_profile

    records = []
    for name in ("apc-id", "apc-step"):
        sim = simulate(preset_profile(name), seed=0)
        records.append(record_from_arrays(name, sim.pcsv_duty, sim.sol_duty, sim.p_eff, kind="apc"))
    text = suite_report(MODELS_DIR, tmp_path, records, units=1, temps=[40], duration=2.0)
    assert text.startswith("## Generalization suite") and "![coverage](suite_coverage.png)" in text
    assert all(f"| {name} |" in text for name in FAMILIES)
    assert (tmp_path / "suite" / "suite.csv").is_file()
    assert (tmp_path / "suite_coverage.png").stat().st_size < 200_000
