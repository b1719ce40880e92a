"""The plant: parameters, API contract, and the paper's characteristics (issue 2, items 1-6).

Every characteristic is measured noise-free on the 10 ms output grid, the way the
TCU samples it; horizons are short so the whole file runs in seconds.
"""

from __future__ import annotations

import hashlib
import itertools
import math
import re

import numpy as np
import pytest

from rig.errors import ConfigError
from rig.plant import STATE_NAMES, STEP_S, Plant, kernel, load_params, simulate
from rig.profiles import build_profile

PCSV_LEVELS = (10, 15, 20, 25, 30)


def steady(
    pcsv: float, sol: float, oil_temp_c: float = 40.0, hold_s: float = 1.5, avg_s: float = 1.0
) -> float:
    """Mean sensed P_eff after settling at constant duties (averages the 50 Hz ripple)."""
    n_hold, n_avg = int(hold_s / STEP_S), int(avg_s / STEP_S)
    n = n_hold + n_avg
    r = simulate(
        np.full(n, float(pcsv)), np.full(n, float(sol)), oil_temp_c=oil_temp_c, noise=False
    )
    return float(r.p_eff[n_hold:].mean())


def phase_lag_deg(which: str, freq: float, lo: float, hi: float, hold: float) -> float:
    """Phase lag of P_eff behind the input (sign-corrected for PCSV's inverse action)."""
    n_settle = int(max(1.0, 1.0 / freq) / STEP_S)
    periods = 1 if freq < 0.5 else 3
    n = n_settle + round(periods / freq / STEP_S)
    t = np.arange(n) * STEP_S
    u = (lo + hi) / 2 - (hi - lo) / 2 * np.cos(2 * np.pi * freq * t)
    if which == "pcsv":
        r = simulate(u, np.full(n, hold), noise=False)
        sign = -1.0
    else:
        r = simulate(np.full(n, hold), u, noise=False)
        sign = 1.0
    t, u, y = t[n_settle:], sign * u[n_settle:], r.p_eff[n_settle:]
    basis = np.column_stack(
        [np.sin(2 * np.pi * freq * t), np.cos(2 * np.pi * freq * t), np.ones_like(t)]
    )
    cu = np.linalg.lstsq(basis, u, rcond=None)[0]
    cy = np.linalg.lstsq(basis, y, rcond=None)[0]
    lag = math.degrees(math.atan2(cu[1], cu[0]) - math.atan2(cy[1], cy[0])) % 360.0
    return lag


# --- parameters ---------------------------------------------------------------------------


def test_shipped_parameters_load_and_every_key_is_validated():
    params = load_params()
    assert params["apc.sol_coil_resistance_ohm"] == 3.2
    assert params["apc.sol_pwm_frequency_hz"] == 50.0
    assert params.source.endswith("default_params.toml")


def test_user_file_overrides_a_subset(tmp_path):
    path = tmp_path / "unit7.toml"
    path.write_text("[apc]\nsol_coil_resistance_ohm = 3.4\n[oil]\nentrained_air_percent = 2\n")
    params = load_params(path)
    assert params["apc.sol_coil_resistance_ohm"] == 3.4
    assert params["oil.entrained_air_percent"] == 2.0
    assert params["mpc.pcsv_coil_resistance_ohm"] == load_params()["mpc.pcsv_coil_resistance_ohm"]


@pytest.mark.parametrize(
    "text, message",
    [
        (
            "[apc]\nsol_coil_resistance_ohm = -3\n",
            "plant.toml: apc.sol_coil_resistance_ohm = -3: must be > 0",
        ),
        ("[apc]\nsol_coil_resistence_ohm = 3\n", "unknown parameter apc.sol_coil_resistence_ohm"),
        ("[valve]\nx = 1\n", "unknown section [valve]"),
        (
            "[apc]\nsol_coil_resistance_ohm = 'high'\n",
            "apc.sol_coil_resistance_ohm = 'high': must be a number",
        ),
        ("[oil]\nentrained_air_percent = 20\n", "oil.entrained_air_percent = 20: must be <= 10"),
        (
            "[apc]\npiston_fill_stroke_mm = 3\n",
            "apc.piston_fill_stroke_mm = 3 must be < apc.piston_max_stroke_mm",
        ),
        ("[apc\n", "not valid TOML"),
    ],
)
def test_bad_parameter_files_name_the_key(tmp_path, text, message):
    path = tmp_path / "plant.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_params(path)
    assert message in str(info.value)
    assert str(info.value).startswith(str(path))


def test_missing_file_and_dict_overrides():
    with pytest.raises(ConfigError, match="no such plant parameter file"):
        load_params("/nonexistent/plant.toml")
    assert load_params(overrides={"sensor.noise_rms_bar": 0.05})["sensor.noise_rms_bar"] == 0.05
    with pytest.raises(
        ConfigError, match=re.escape("overrides: sensor.lag_ms = 0: must be >= 0.01")
    ):
        load_params(overrides={"sensor.lag_ms": 0})


def test_kernel_index_constants_follow_the_name_tables():
    for i, name in enumerate(kernel.PARAM_NAMES):
        assert getattr(kernel, "P_" + name.upper()) == i
    assert len(kernel.MPC_STATE_NAMES) == 10 and len(kernel.APC_STATE_NAMES) == 9
    assert len(set(kernel.PARAM_NAMES)) == kernel.N_PARAMS


def test_every_shipped_parameter_reaches_the_kernel():
    """Changing any parameter by 10 % changes the derived vector (no dead keys)."""
    from rig.plant.model import derive

    base = load_params()
    temps = (
        40.0,
        -10.0,
        90.0,
    )  # some keys act only away from 40 C: viscosity, mass scaling, pcr floor
    reference = [derive(base, t) for t in temps]
    for section, keys in base.as_dict().items():
        for key, value in keys.items():
            dotted = f"{section}.{key}"
            if dotted in (
                "numerics.substep_ms",
                "sensor.noise_rms_bar",
                "apc.sol_pwm_frequency_hz",
            ):
                continue  # used by the Plant itself, not the right-hand side
            try:
                params = base.replace({dotted: value * 1.1 if value else 0.1})
            except ConfigError:
                params = base.replace({dotted: value * 0.9})
            changed = [
                not np.array_equal(derive(params, t), ref)
                for t, ref in zip(temps, reference, strict=True)
            ]
            assert any(changed), dotted


# --- API contract -------------------------------------------------------------------------


def test_plant_contract():
    plant = Plant(seed=3)
    assert Plant.STEP_S == STEP_S == 0.01
    assert len(plant.state_names) == 19 and plant.state_names == STATE_NAMES
    assert set(plant.state) == set(STATE_NAMES)
    p_line, p_eff = plant.step(10.0, 100.0)
    assert isinstance(p_line, float) and isinstance(p_eff, float)
    for _ in range(9):
        plant.step(10.0, 100.0)
    assert plant.time == pytest.approx(0.1)
    plant.reset()
    assert plant.time == 0.0


def test_seeded_noise_repeats_and_step_equals_run_equals_simulate():
    rng = np.random.default_rng(0)
    pcsv = rng.uniform(10, 30, 300)
    sol = rng.uniform(20, 100, 300)
    stepped = Plant(seed=11)
    stepped.reset(pcsv[0], sol[0])
    by_step = np.array([stepped.step(a, b) for a, b in zip(pcsv, sol, strict=True)])
    batch = Plant(seed=11)
    batch.reset(pcsv[0], sol[0])
    by_run = np.column_stack(batch.run(pcsv, sol))
    result = simulate(pcsv, sol, seed=11)
    np.testing.assert_array_equal(by_step, by_run)
    np.testing.assert_array_equal(by_run, np.column_stack([result.p_line, result.p_eff]))
    np.testing.assert_array_equal(result.t, np.arange(300) * STEP_S)
    other = simulate(pcsv, sol, seed=12)
    assert not np.array_equal(other.p_eff, result.p_eff)


def test_noise_rms_and_switch():
    n = 3000
    pcsv, sol = np.full(n, 20.0), np.full(n, 100.0)
    clean = simulate(pcsv, sol, noise=False)
    noisy = simulate(pcsv, sol, seed=5)
    for channel in ("p_line", "p_eff"):
        residual = getattr(noisy, channel) - getattr(clean, channel)
        assert 0.018 < residual.std() < 0.022
    again = simulate(pcsv, sol, noise=False)
    np.testing.assert_array_equal(again.p_eff, clean.p_eff)


def test_simulate_accepts_a_profile():
    profile = build_profile("step", pcsv_range=(10, 30), levels=3, period=0.5)
    result = simulate(profile, noise=False)
    assert len(result.p_eff) == len(profile.t)
    np.testing.assert_array_equal(result.pcsv_duty, profile.pcsv_duty)


def test_duties_are_clipped_and_nan_rejected():
    plant = Plant(noise=False)
    plant.step(150.0, -20.0)  # clipped to 100 / 0
    with pytest.raises(ValueError, match="pcsv_duty"):
        plant.step(float("nan"), 50.0)
    with pytest.raises(ValueError, match="sol_duty"):
        simulate(np.full(3, 10.0), np.array([1.0, np.nan, 2.0]))
    a = simulate(np.full(50, 130.0), np.full(50, -5.0), noise=False)
    b = simulate(np.full(50, 100.0), np.full(50, 0.0), noise=False)
    np.testing.assert_array_equal(a.p_line, b.p_line)


@pytest.mark.parametrize("temp", [-20.5, 90.5, float("nan")])
def test_oil_temperature_outside_range_is_a_config_error(temp):
    with pytest.raises(ConfigError, match="oil temperature"):
        Plant(oil_temp_c=temp)


def test_temperature_acts_through_viscosity_and_coil_resistance():
    from rig.plant.model import derive

    params = load_params()
    cold, warm = derive(params, -20.0), derive(params, 90.0)
    assert cold[kernel.P_SOL_R] < warm[kernel.P_SOL_R]
    assert cold[kernel.P_PISTON_B] > 10 * warm[kernel.P_PISTON_B]
    assert cold[kernel.P_PCR] > warm[kernel.P_PCR]


def test_sensor_is_sampled_and_held_at_the_step_end():
    """The sensed value moves only once per 10 ms step and lags the true pressure by about 1 ms."""
    plant = Plant(noise=False)
    plant.reset(10.0, 100.0)
    first = plant.step(30.0, 100.0)
    true_line = plant.state["line_pressure_pa"] / 1e5
    assert first[0] != true_line  # the transducer lags
    assert abs(first[0] - true_line) < 0.5


# --- bit-for-bit reference ------------------------------------------------------------------

# SHA-256 of the float64 bytes of the outputs (bar) and the final physical state, and every
# 60th output row, as the kernel before its speed-up produced them (x86-64, glibc libm).
# The inputs come from PCG64 and linspace only, which are bit-exact on every platform.
KERNEL_REFERENCE = {
    "held-40C-seed7-step": (
        "55588d8328e2277034975b844e3beeb00c9a583167618b5c49cb1bdfc3b7573c",
        [
            7.754924090312055,
            6.957713214754649,
            7.087821294747899,
            1.73063966320143,
            6.597375287443668,
            -0.8890792432342255,
            6.445753075458878,
            0.6393282445625118,
            6.561360392012179,
            2.1446193842644647,
            7.399820268157335,
            -1.324895013183193,
            6.478100011338249,
            -0.9437124622491728,
        ],
    ),
    "toggled-cold-noisefree-run": (
        "d0a51e748370d08667ba05eef64989146fc3b91b02f2c7030f2b9d3c4ee3681a",
        [
            6.198703381792521,
            -1.4999999999999896,
            6.353491977258951,
            2.6989393340470578,
            6.540708784422804,
            2.3648849747171465,
            7.2470540941937545,
            0.5583561392100991,
            7.78419508278019,
            0.763685421542802,
        ],
    ),
    "ramps-hot-seed3-run": (
        "55276e4f89b595f25ba9ac1676a4858ddd7aa5341c19cbe7c3ebbd9aa74a18fa",
        [
            8.032978450887326,
            -1.5511133006262834,
            7.630210549249518,
            -1.5160234402156234,
            7.335344015226309,
            -1.5114517876126443,
            7.023888640429176,
            -1.4809078439142087,
            6.712551821717597,
            4.900540346849512,
        ],
    ),
}


def reference_case(name: str) -> tuple[np.ndarray, np.ndarray]:
    """Outputs (n x 2, bar) and final physical state of one reference case."""
    rng = np.random.default_rng(2012)
    held = np.repeat(rng.uniform(10.0, 30.0, 80), 5), np.repeat(rng.uniform(0.0, 100.0, 80), 5)
    toggled = np.linspace(30.0, 10.0, 300), np.tile(np.repeat([0.0, 100.0, 37.5], 25), 4)
    ramps = np.linspace(10.0, 30.0, 300), np.linspace(0.0, 100.0, 300)
    cases = {  # duties, oil temperature, noise seed (None: noise off), one call per step
        "held-40C-seed7-step": (held, 40.0, 7, True),
        "toggled-cold-noisefree-run": (toggled, -20.0, None, False),
        "ramps-hot-seed3-run": (ramps, 90.0, 3, False),
    }
    (pcsv, sol), oil_temp_c, seed, by_step = cases[name]
    plant = Plant(oil_temp_c=oil_temp_c, seed=seed, noise=seed is not None)
    plant.reset(pcsv[0], sol[0])
    if by_step:
        out = np.array([plant.step(a, b) for a, b in zip(pcsv.tolist(), sol.tolist(), strict=True)])
    else:
        out = np.column_stack(plant.run(pcsv, sol))
    return out, np.array(list(plant.state.values()))


@pytest.mark.parametrize("name", sorted(KERNEL_REFERENCE))
def test_kernel_reproduces_the_reference_bit_for_bit(name):
    """Speed-ups of the kernel keep every float: same outputs, same noise stream, same state."""
    out, state = reference_case(name)
    digest, rows = KERNEL_REFERENCE[name]
    np.testing.assert_array_equal(out[::60].ravel(), np.array(rows))
    assert hashlib.sha256(np.concatenate([out.ravel(), state]).tobytes()).hexdigest() == digest


# --- item 1: SOL 100 %, PCSV 10 -> 30 % -------------------------------------------------------


def test_item1_pcsv_map_at_sol_100():
    p_eff = [steady(d, 100) for d in PCSV_LEVELS]
    assert all(a > b for a, b in itertools.pairwise(p_eff)), p_eff
    assert p_eff[0] == pytest.approx(7.4, abs=0.2)
    assert p_eff[-1] == pytest.approx(5.5, abs=0.2)


# --- item 2: SOL maps at PCSV 10/20/30 % --------------------------------------------------------


def test_item2_sol_maps_independent_of_pcsv_below_saturation():
    duties = np.arange(30, 101, 5)
    maps = {pcsv: np.array([steady(pcsv, d) for d in duties]) for pcsv in (10, 20, 30)}
    saturation = {pcsv: steady(pcsv, 100) for pcsv in (10, 20, 30)}
    item1 = dict(
        zip((10, 20, 30), (steady(10, 100), steady(20, 100), steady(30, 100)), strict=True)
    )
    unsaturated = np.ones(duties.size, bool)
    for pcsv in maps:
        unsaturated &= maps[pcsv] < saturation[pcsv] - 0.1
    assert unsaturated.sum() >= 6
    spread = np.ptp(np.array([maps[p][unsaturated] for p in maps]), axis=0)
    assert spread.max() <= 0.15, dict(zip(duties[unsaturated], spread, strict=True))
    for pcsv in maps:
        plateau = maps[pcsv][duties >= 85].mean()
        assert plateau == pytest.approx(item1[pcsv], abs=0.2)
    assert saturation[10] > saturation[20] > saturation[30]
    for pcsv in maps:
        assert np.all(maps[pcsv][duties <= 45] < 0)


# --- items 3 and 4: phase lag of P_eff ----------------------------------------------------------


@pytest.fixture(scope="module")
def lags():
    freqs = (0.1, 1.0, 5.0, 7.0, 10.0)
    pcsv = {f: phase_lag_deg("pcsv", f, 10, 30, 100) for f in freqs}
    sol = {f: phase_lag_deg("sol", f, 64, 74, 10) for f in freqs}
    return pcsv, sol


def test_item3_pcsv_sweep_phase_lag(lags):
    pcsv, _ = lags
    assert pcsv[0.1] < 3.0
    assert pcsv[1.0] >= 3 * pcsv[0.1]
    assert pcsv[5.0] >= 15.0


def test_item4_sol_sweep_lags_more_and_grows(lags):
    pcsv, sol = lags
    freqs = sorted(sol)
    for f in freqs:
        assert sol[f] > pcsv[f], (f, sol[f], pcsv[f])
    assert all(sol[a] < sol[b] for a, b in itertools.pairwise(freqs)), sol
    assert max(sol[f] for f in (5.0, 7.0, 10.0)) >= 90.0


# --- item 5: hysteresis / variability near 60-65 % SOL -------------------------------------------


def test_item5_hysteresis_near_60_to_65_percent_sol():
    n = 2500  # 25 s up, 25 s down, PCSV 10 %
    up = np.linspace(40, 90, n)
    sol = np.concatenate([up, up[::-1]])
    r = simulate(np.full(2 * n, 10.0), sol, noise=False)
    rising, falling = r.p_eff[:n], r.p_eff[n:][::-1]

    def gap(lo, hi):
        sel = (up >= lo) & (up < hi)
        return abs(rising[sel].mean() - falling[sel].mean()), rising[sel].std()

    centres = np.arange(42, 90, 2)
    gaps = {c: gap(c - 1, c + 1)[0] for c in centres}
    band = max(g for c, g in gaps.items() if 58 <= c <= 66)
    outside = max(g for c, g in gaps.items() if c <= 52 or c >= 74)
    assert band >= 0.3, gaps
    assert band >= 2 * outside, gaps
    variability = max(gap(c - 1, c + 1)[1] for c in (60, 62, 64))
    assert variability >= 0.2


# --- item 6: stability over the duty box and the oil-temperature range ---------------------------


@pytest.mark.parametrize("oil_temp_c", [-20.0, 40.0, 90.0])
def test_item6_stable_for_steps_and_multisine(oil_temp_c):
    corners = [(0, 0), (0, 100), (100, 0), (100, 100), (10, 100), (30, 20)]
    pcsv = np.concatenate([np.full(60, float(a)) for a, _ in corners + corners[::-1]])
    sol = np.concatenate([np.full(60, float(b)) for _, b in corners + corners[::-1]])
    steps = simulate(pcsv, sol, oil_temp_c=oil_temp_c, noise=False)
    ms = build_profile("multisine", duration=10.0, seed=7, pcsv_range=(0, 100), sol_range=(0, 100))
    multi = simulate(ms, oil_temp_c=oil_temp_c, noise=False)
    for r in (steps, multi):
        for p in (r.p_line, r.p_eff):
            assert np.all(np.isfinite(p))
        assert r.p_line.min() > -1.0 and r.p_line.max() < 12.0
        assert r.p_eff.min() > -2.0 and r.p_eff.max() < 12.0
