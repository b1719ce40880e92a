"""Excitation profiles: every type, every preset, the CLI options and every error path."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from rig.errors import ProfileError
from rig.profiles import (
    PRESETS,
    TYPES,
    Profile,
    add_profile_arguments,
    build_profile,
    profile_from_args,
)
from rig.profiles.multisine import crest_factor, frequency_bins
from rig.vocab import STEP_S


def check_grid(profile: Profile) -> None:
    n = len(profile)
    assert n >= 2
    np.testing.assert_allclose(profile.t, STEP_S * np.arange(n), atol=1e-12)
    for duty in (profile.pcsv_duty, profile.sol_duty):
        assert duty.dtype == float and duty.shape == (n,)
        assert duty.min() >= 0.0 and duty.max() <= 100.0
        np.testing.assert_array_equal(
            duty, np.rint(duty / 0.01) * 0.01
        )  # on the CAN matrix's 0.01 % steps
    json.dumps(profile.meta)


def test_const():
    profile = build_profile("const", duration=1.0, pcsv=20, sol=55.5)
    check_grid(profile)
    assert len(profile) == 100 and profile.duration == pytest.approx(1.0)
    assert set(profile.pcsv_duty) == {20.0} and set(profile.sol_duty) == {55.5}
    assert profile.meta["type"] == "const" and profile.meta["parameters"] == {
        "pcsv": 20.0,
        "sol": 55.5,
    }


def test_defaults_vary_pcsv_and_hold_sol():
    profile = build_profile("sine", duration=4.0)
    assert profile.pcsv_duty.min() == 10.0 and profile.pcsv_duty.max() == 30.0
    assert set(profile.sol_duty) == {100.0}
    apc = build_profile("sine", duration=4.0, sol_range=(20, 100))
    assert set(apc.pcsv_duty) == {10.0}  # an input without a range holds its default
    assert apc.sol_duty.min() == 20.0 and apc.sol_duty.max() == 100.0


def test_ramp_goes_up_and_down_and_hits_both_ends():
    profile = build_profile("ramp", duration=10.0, sol_range=(30, 90), pcsv=10)
    check_grid(profile)
    sol = profile.sol_duty
    peak = int(np.argmax(sol))
    assert sol[0] == 30.0 and sol[-1] == 30.0 and sol.max() == 90.0
    assert np.all(np.diff(sol[: peak + 1]) >= 0) and np.all(np.diff(sol[peak:]) <= 0)
    up = build_profile("ramp", duration=10.0, cycles=0.5)
    assert (
        up.pcsv_duty[0] == 10.0 and up.pcsv_duty[-1] == 30.0 and np.all(np.diff(up.pcsv_duty) >= 0)
    )


def test_step_updown_levels_and_period():
    profile = build_profile("step", levels=3, period=0.5, pcsv_range=(10, 30))
    check_grid(profile)
    assert profile.duration == pytest.approx(2.5)  # 2 * levels - 1 holds
    holds = profile.pcsv_duty.reshape(5, 50)
    assert np.all(holds == holds[:, :1])
    np.testing.assert_array_equal(holds[:, 0], [10, 20, 30, 20, 10])
    assert profile.meta["seed"] is None


def test_step_random_order_is_seeded_and_always_steps():
    a = build_profile("step", order="random", levels=4, period=0.1, duration=5.0, seed=7)
    b = build_profile("step", order="random", levels=4, period=0.1, duration=5.0, seed=7)
    np.testing.assert_array_equal(a.pcsv_duty, b.pcsv_duty)
    holds = a.pcsv_duty[::10]
    assert np.all(np.diff(holds) != 0) and set(np.round(holds, 2)) <= {10.0, 16.67, 23.33, 30.0}
    assert a.meta["seed"] == 7


def test_sine_frequency():
    profile = build_profile("sine", freq=2.0, duration=5.0, pcsv_range=(10, 30))
    check_grid(profile)
    spectrum = np.abs(np.fft.rfft(profile.pcsv_duty - profile.pcsv_duty.mean()))
    assert np.fft.rfftfreq(len(profile), STEP_S)[np.argmax(spectrum)] == pytest.approx(2.0)
    assert profile.pcsv_duty[0] == 10.0


def test_multisine_is_the_papers_fifty_sines_below_10_hz():
    profile = build_profile("multisine", duration=60.0, seed=3, sol_range=(20, 100), pcsv=10)
    check_grid(profile)
    x = profile.sol_duty - profile.sol_duty.mean()
    spectrum = np.abs(np.fft.rfft(x))
    freqs = np.fft.rfftfreq(len(x), STEP_S)
    lines = freqs[spectrum > 1e-3 * spectrum.max()]
    assert len(lines) == 50 and lines.max() <= 10.0 and lines.min() >= 0.05
    assert profile.sol_duty.min() == 20.0 and profile.sol_duty.max() == 100.0
    assert profile.meta["parameters"]["n_sines"] == 50 and profile.meta["seed"] == 3


def test_multisine_seed_reproduces_and_inputs_are_independent():
    a = build_profile("multisine", duration=20.0, seed=11, pcsv_range=(10, 30), sol_range=(20, 100))
    b = build_profile("multisine", duration=20.0, seed=11, pcsv_range=(10, 30), sol_range=(20, 100))
    c = build_profile("multisine", duration=20.0, seed=12, pcsv_range=(10, 30), sol_range=(20, 100))
    np.testing.assert_array_equal(a.sol_duty, b.sol_duty)
    assert not np.array_equal(a.sol_duty, c.sol_duty)
    assert abs(np.corrcoef(a.pcsv_duty, a.sol_duty)[0, 1]) < 0.5
    unseeded = build_profile("multisine", duration=5.0)
    again = build_profile("multisine", duration=5.0, seed=unseeded.meta["seed"])
    np.testing.assert_array_equal(unseeded.pcsv_duty, again.pcsv_duty)


def test_multisine_band_and_count_options():
    profile = build_profile("multisine", duration=20.0, seed=1, band=(1.0, 4.0), n_sines=10)
    spectrum = np.abs(np.fft.rfft(profile.pcsv_duty - profile.pcsv_duty.mean()))
    freqs = np.fft.rfftfreq(len(profile), STEP_S)[spectrum > 1e-3 * spectrum.max()]
    assert len(freqs) == 10 and freqs.min() >= 1.0 and freqs.max() <= 4.0
    bins = frequency_bins(2000, 50, (0.05, 10.0), "linear")
    assert np.all(bins % bins[0] == 0) and len(set(bins)) == 50  # harmonics of one base


@pytest.mark.parametrize("spacing", ["log", "linear"])
def test_low_crest_variant_has_lower_crest_factor(spacing):
    random = build_profile("multisine", duration=30.0, seed=4, spacing=spacing)
    low = build_profile("multisine", duration=30.0, seed=4, spacing=spacing, crest="low")
    assert crest_factor(low.pcsv_duty) < 0.85 * crest_factor(random.pcsv_duty)
    assert low.meta["pcsv_crest_factor"] < random.meta["pcsv_crest_factor"]


def test_csv_resamples_onto_the_grid(tmp_path):
    path = tmp_path / "traj.csv"
    path.write_text(
        "# my trajectory\nt,sol_duty,pcsv_duty,note\n1.0,20,10,a\n\n2.0,40,30,b\n3.0,40,30,c\n"
    )
    linear = build_profile("csv", file=str(path))
    check_grid(linear)
    assert len(linear) == 201
    assert (
        linear.pcsv_duty[0] == 10.0
        and linear.pcsv_duty[50] == 20.0
        and linear.sol_duty[100] == 40.0
    )
    hold = build_profile("csv", file=str(path), interp="hold", duration=1.5)
    assert len(hold) == 150 and hold.pcsv_duty[99] == 10.0 and hold.pcsv_duty[100] == 30.0
    assert linear.meta["parameters"]["file"] == str(path)


def test_csv_reads_back_a_simulate_output(tmp_path):
    original = build_profile("mpc-step", period=0.2)
    path = tmp_path / "sim.csv"
    rows = [
        f"{t:.2f},{p:.2f},{s:.2f},7.1,7.0"
        for t, p, s in zip(original.t, original.pcsv_duty, original.sol_duty, strict=True)
    ]
    path.write_text("t,pcsv_duty,sol_duty,p_line,p_eff\n" + "\n".join(rows) + "\n")
    again = build_profile("csv", file=str(path))
    np.testing.assert_array_equal(again.pcsv_duty, original.pcsv_duty)
    np.testing.assert_array_equal(again.sol_duty, original.sol_duty)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets(name):
    preset = PRESETS[name]
    profile = build_profile(name)
    check_grid(profile)
    assert profile.name == name and profile.meta["preset"] == name
    assert profile.meta["kind"] == preset.kind == profile.kind
    pcsv_moves = profile.pcsv_duty.min() < profile.pcsv_duty.max()
    sol_moves = profile.sol_duty.min() < profile.sol_duty.max()
    if preset.kind == "mpc":
        assert set(profile.sol_duty) == {100.0} and pcsv_moves
        assert profile.pcsv_duty.min() == 10.0 and profile.pcsv_duty.max() == 30.0
    elif preset.kind == "apc":
        assert set(profile.pcsv_duty) == {10.0} and sol_moves
        assert profile.sol_duty.min() == 20.0 and profile.sol_duty.max() == 100.0
    else:
        assert pcsv_moves and sol_moves
    if name.endswith("-id"):
        assert 120.0 <= profile.duration <= 150.0
    else:
        assert 20.0 <= profile.duration <= 30.0
    np.testing.assert_array_equal(build_profile(name).sol_duty, profile.sol_duty)  # reproducible


def test_preset_options_override():
    profile = build_profile("apc-id", duration=10.0, seed=9, sol_range=(0, 100))
    assert profile.duration == pytest.approx(10.0) and profile.meta["seed"] == 9
    assert profile.sol_duty.min() == 0.0 and set(profile.pcsv_duty) == {10.0}
    held = build_profile("mpc-slow", pcsv=15)
    assert set(held.pcsv_duty) == {15.0}
    assert build_profile("apc-id", duration=10.0).meta["seed"] == PRESETS["apc-id"].seed
    # validation seeds differ from the training seeds
    assert PRESETS["combined"].seed not in (PRESETS["mpc-id"].seed, PRESETS["apc-id"].seed)


def test_every_type_and_preset_is_known():
    assert set(TYPES) == {"const", "ramp", "step", "sine", "multisine", "aprbs", "csv"}
    assert set(PRESETS) == {
        "mpc-id",
        "apc-id",
        "combined-id",
        "mpc-slow",
        "mpc-step",
        "apc-slow",
        "apc-step",
        "combined",
        "aprbs-mpc-id",
        "aprbs-apc-id",
        "aprbs-id",
    }


@pytest.mark.parametrize(
    "name, options, match",
    [
        ("nope", {}, "unknown profile 'nope'"),
        ("const", {"pcsv": 101}, "pcsv duty 101 % is outside 0-100 %"),
        ("const", {"sol": -1}, "sol duty -1 % is outside"),
        ("const", {"pcsv_range": (10, 30)}, "constant duties only"),
        ("sine", {"sol_range": (20, 120)}, "sol_range duty 120 %"),
        ("sine", {"pcsv_range": (30, 10)}, "LO must be below HI"),
        ("sine", {"pcsv_range": 5}, r"must be a \(LO, HI\) pair"),
        ("sine", {"pcsv": 10, "pcsv_range": (10, 30)}, "either pcsv or pcsv_range"),
        ("sine", {"freq": 60}, "Nyquist"),
        ("sine", {"freq": 0}, "freq must be positive"),
        ("sine", {"levels": 3}, "takes no option levels"),
        ("multisine", {"band": 60}, "above the 50 Hz Nyquist"),
        ("multisine", {"band": (5, 2)}, "LO < HI"),
        ("multisine", {"band": "x"}, "band must be"),
        ("multisine", {"n_sines": 0}, "n_sines must be a positive integer"),
        ("multisine", {"crest": "tiny"}, "crest must be one of random, low"),
        ("multisine", {"spacing": "odd"}, "spacing must be one of"),
        ("multisine", {"n_sines": 50, "band": (1, 2)}, "do not fit"),
        ("step", {"levels": 1}, "levels must be an integer of at least 2"),
        ("step", {"period": 0.001}, "period must be at least"),
        ("step", {"order": "up"}, "order must be one of"),
        ("ramp", {"cycles": 0.3}, "multiple of 0.5"),
        ("csv", {}, "needs a file"),
        ("csv", {"file": "x.csv", "pcsv": 10}, "takes its duties from the file"),
    ],
)
def test_errors(name, options, match):
    with pytest.raises(ProfileError, match=match):
        build_profile(name, duration=20.0 if name == "multisine" else None, **options)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"duration": 0.0}, "duration must be positive"),
        ({"duration": 0.015}, "at least 0.02 s"),
        ({"duration": float("nan")}, "duration must be finite"),
        ({"seed": -1}, "seed must be a non-negative integer"),
    ],
)
def test_duration_and_seed_errors(kwargs, match):
    with pytest.raises(ProfileError, match=match):
        build_profile("multisine", **kwargs)


@pytest.mark.parametrize(
    "text, match",
    [
        ("", "empty file"),
        ("# only a comment\n", "empty file"),
        ("t,pcsv_duty\n0,10\n", r":1: header lacks column\(s\) sol_duty"),
        ("0,10,100\n1,10,100\n", r":1: header lacks column\(s\) t, pcsv_duty, sol_duty"),
        ("t,pcsv_duty,sol_duty\n", "needs at least 2 data rows, found 0"),
        ("t,pcsv_duty,sol_duty\n0,10,100\n", "needs at least 2 data rows, found 1"),
        (
            "t,pcsv_duty,sol_duty\n0,10,100\n1,abc,100\n",
            r":3: pcsv_duty 'abc' is not a finite number",
        ),
        (
            "t,pcsv_duty,sol_duty\n0,10,100\n1,10,nan\n",
            r":3: sol_duty 'nan' is not a finite number",
        ),
        ("t,pcsv_duty,sol_duty\n0,10,100\n1,10\n", r":3: expected 3 fields, got 2"),
        ("t,pcsv_duty,sol_duty\n0,10,100\n1,10,101\n", r":3: sol_duty 101 is outside 0-100 %"),
        ("t,pcsv_duty,sol_duty\n0,10,100\n\n0,10,100\n", r":4: t 0 does not increase"),
        ("t,pcsv_duty,sol_duty\n0,10,100\n0.005,10,100\n", "spans less than two 10 ms steps"),
    ],
)
def test_csv_errors_name_file_and_line(tmp_path, text, match):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ProfileError, match=match) as info:
        build_profile("csv", file=str(path))
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_csv_missing_file_and_too_long_duration(tmp_path):
    with pytest.raises(ProfileError, match=r"missing\.csv: cannot read"):
        build_profile("csv", file=str(tmp_path / "missing.csv"))
    path = tmp_path / "short.csv"
    path.write_text("t,pcsv_duty,sol_duty\n0,10,100\n1,10,100\n")
    with pytest.raises(ProfileError, match=r"duration 5 s exceeds the 1\.01 s in the file"):
        build_profile("csv", file=str(path), duration=5.0)


def parse(argv):
    parser = argparse.ArgumentParser()
    add_profile_arguments(parser)
    return profile_from_args(parser.parse_args(argv))


def test_cli_arguments_build_profiles(tmp_path):
    profile = parse(
        [
            "multisine",
            "--duration",
            "10",
            "--seed",
            "5",
            "--pcsv",
            "10",
            "--sol",
            "30:90",
            "--band",
            "0.2:5",
            "--n-sines",
            "20",
            "--crest",
            "low",
            "--spacing",
            "linear",
        ]
    )
    assert set(profile.pcsv_duty) == {10.0} and profile.sol_duty.min() == 30.0
    assert profile.meta["parameters"]["band"] == [0.2, 5.0] and profile.meta["seed"] == 5
    step = parse(["apc-step", "--levels", "3", "--period", "1", "--order", "random", "--seed", "2"])
    assert step.meta["preset"] == "apc-step" and step.duration == pytest.approx(5.0)
    assert parse(["sine", "--freq", "1", "--duration", "2"]).meta["parameters"]["freq"] == 1.0
    assert parse(["ramp", "--cycles", "2", "--duration", "4"]).meta["parameters"]["cycles"] == 2.0
    path = tmp_path / "p.csv"
    path.write_text("t,pcsv_duty,sol_duty\n0,10,100\n1,20,100\n")
    assert len(parse(["csv", "--file", str(path), "--interp", "hold"])) == 101


def test_cli_rejects_malformed_values(capsys):
    with pytest.raises(SystemExit):
        parse(["const", "--pcsv", "ten"])
    assert "expected a duty D or a range LO:HI" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parse(["multisine", "--band", "1:2:3"])
    assert "expected HI or LO:HI in Hz" in capsys.readouterr().err
    with pytest.raises(ProfileError, match="takes no option freq"):
        parse(["step", "--freq", "2"])


def test_the_presets_are_the_vocabulary_s_in_campaign_order():
    from rig.vocab import CAMPAIGN_ORDER, PresetName, RecordKind

    assert tuple(PRESETS) == CAMPAIGN_ORDER == tuple(p.value for p in PresetName)
    for preset in PRESETS.values():
        assert isinstance(preset.kind, RecordKind)
        profile = build_profile(preset.name, duration=10.0)
        assert profile.kind is preset.kind and type(profile.meta["kind"]) is str
