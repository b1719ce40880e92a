"""``rig simulate``: CSV and plot from a profile or preset, errors as one line."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from rig.cli import main
from rig.plant import load_params, simulate
from rig.profiles import build_profile


def read_csv(path):
    with open(path, newline="") as handle:
        rows = list(csv.reader(handle))
    return rows[0], np.array(rows[1:], dtype=float)


def test_preset_to_csv_and_plot_matches_the_library(tmp_path):
    out, png = tmp_path / "apc.csv", tmp_path / "apc.png"
    assert (
        main(
            [
                "simulate",
                "apc-step",
                "--period",
                "0.5",
                "--seed",
                "4",
                "-o",
                str(out),
                "--plot",
                str(png),
            ]
        )
        == 0
    )
    header, data = read_csv(out)
    assert header == ["t", "pcsv_duty", "sol_duty", "p_line", "p_eff"]
    expected = simulate(build_profile("apc-step", period=0.5, seed=4), seed=4)
    assert data.shape == (len(expected.t), 5)
    np.testing.assert_allclose(data[:, 0], expected.t, atol=1e-9)
    np.testing.assert_allclose(data[:, 3], expected.p_line, atol=6e-5)
    np.testing.assert_allclose(data[:, 4], expected.p_eff, atol=6e-5)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_options_reach_the_plant(tmp_path):
    params = tmp_path / "unit.toml"
    params.write_text("[mpc]\nregulator_spring_preload_n = 16.0\n")
    out = tmp_path / "const.csv"
    assert (
        main(
            [
                "simulate",
                "const",
                "--pcsv",
                "20",
                "--sol",
                "100",
                "--duration",
                "0.5",
                "--no-noise",
                "--oil-temp",
                "0",
                "--plant-params",
                str(params),
                "-o",
                str(out),
            ]
        )
        == 0
    )
    _, data = read_csv(out)
    expected = simulate(
        np.full(50, 20.0),
        np.full(50, 100.0),
        params=load_params(params),
        oil_temp_c=0.0,
        noise=False,
    )
    np.testing.assert_allclose(data[:, 4], expected.p_eff, atol=6e-5)
    default = simulate(np.full(50, 20.0), np.full(50, 100.0), oil_temp_c=0.0, noise=False)
    assert abs(data[-1, 3] - default.p_line[-1]) > 0.1


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--oil-temp", "95"], "oil temperature 95.0 C: must be within -20..90 C"),
        (["--sol", "120"], "sol"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, extra, message):
    code = main(["simulate", "const", "--duration", "0.2", "-o", str(tmp_path / "x.csv"), *extra])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("rig simulate: error:") and message in err
    assert err.count("\n") == 1


def test_bad_parameter_file_names_the_key(tmp_path, capsys):
    params = tmp_path / "plant.toml"
    params.write_text("[apc]\nsol_coil_resistance_ohm = -3\n")
    code = main(
        [
            "simulate",
            "const",
            "--duration",
            "0.2",
            "--plant-params",
            str(params),
            "-o",
            str(tmp_path / "x.csv"),
        ]
    )
    assert code == 2
    assert f"{params}: apc.sol_coil_resistance_ohm = -3: must be > 0" in capsys.readouterr().err


def test_unwritable_output(tmp_path, capsys):
    code = main(["simulate", "const", "--duration", "0.2", "-o", str(tmp_path / "no" / "x.csv")])
    assert code == 2
    assert "cannot write" in capsys.readouterr().err
