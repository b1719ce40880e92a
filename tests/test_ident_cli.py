"""``rig identify`` end to end on small synthetic logs and on a CSV."""

import json

import numpy as np
import pytest
from test_ident_dataset import write_log

from rig.cli import main
from rig.ident import CombinedModel, load_model
from rig.profiles.presets import PCSV_HOLD, SOL_HOLD
from rig.vocab import PresetName, RecordKind

#: Small toy networks, one step ahead, on the paper recipe (the robust recipe's extra checks
#: are exercised by test_ident_gate and test_ident_segments).
FAST = [
    "--recipe",
    "paper",
    "--mode",
    "one_step",
    "--hidden",
    "2",
    "--restarts",
    "3",
    "--no-progress",
    "--mpc-delays",
    "3",
    "2",
    "--apc-delays",
    "3",
    "2",
]


def _toy(pcsv, sol):
    """A toy cascade: a supply level set by PCSV limits a lagged, saturating SOL response."""
    level = 8.0 - 0.12 * (pcsv - 10.0)
    target = np.clip((sol - 50.0) * 0.2, -1.5, None)
    p = np.zeros(len(sol))
    for k in range(1, len(sol)):
        p[k] = min(0.8 * p[k - 1] + 0.2 * target[k - 1], level[k - 1])
    return np.round(p, 3)


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("logs")
    rng = np.random.default_rng(0)
    n = 600

    def smooth(lo, hi):
        """Random levels held 30 steps, edges smoothed: the toy settles at each, as the
        acceptance check's held inputs ask of the networks."""
        levels = np.repeat(rng.uniform(lo, hi, n // 30 + 1), 30)[: n + 4]
        return np.round(np.convolve(levels, np.ones(5) / 5, mode="valid")[:n], 2)

    P, K = PresetName, RecordKind
    sets = {
        P.MPC_ID: (smooth(10, 30), np.full(n, SOL_HOLD), K.MPC),
        P.APC_ID: (np.full(n, PCSV_HOLD), smooth(20, 100), K.APC),
        P.APC_STEP: (np.full(n, PCSV_HOLD), np.repeat([30.0, 70.0, 90.0, 50.0], n // 4), K.APC),
        P.COMBINED: (smooth(10, 30), smooth(20, 100), K.COMBINED),
        P.COMBINED_ID: (smooth(10, 30), smooth(20, 100), K.COMBINED),
    }
    paths = {}
    for name, (pcsv, sol, kind) in sets.items():
        paths[name] = write_log(
            d / f"{name}.log",
            pcsv,
            sol,
            _toy(pcsv, sol),
            meta={"experiment": {"preset": name.value, "profile": {"kind": kind.value}}},
        )
    return paths


def test_identify_logs_writes_models_metrics_and_report(tmp_path, logs, capsys):
    out, report = tmp_path / "models", tmp_path / "report"
    training = [str(path) for name, path in logs.items() if name != "combined-id"]
    code = main(["identify", *training, "-o", str(out), "--report", str(report), *FAST])
    assert code == 0
    for name in (
        "mpc.npz",
        "apc.npz",
        "combined.npz",
        "baselines/apc_arx.npz",
        "baselines/mpc_hammerstein.npz",
        "baselines/apc_arx_oe.npz",
        "baselines/mpc_hammerstein_oe.npz",
    ):
        assert (out / name).is_file(), name
    combined = load_model(out / "combined.npz")
    assert isinstance(combined, CombinedModel) and combined.apc.structure.na == 3
    for name in ("mpc.npz", "combined.npz"):  # accepted: no mark, loadable as is
        assert "rejected" not in json.loads(bytes(np.load(out / name)["header"]))
    metrics = json.loads((report / "metrics.json").read_text())
    assert set(metrics) == {"mpc-id", "apc-id", "apc-step", "combined"}
    for per_model in metrics.values():
        assert set(per_model) == {"rnn", "arx", "hammerstein", "arx_oe", "hammerstein_oe"}
        for modes in per_model.values():
            assert set(modes) == {"one_step", "free_run"}
            assert set(modes["free_run"]) == {"rmse", "max_abs", "p99_abs", "fit_percent"}
    assert metrics["apc-id"]["rnn"]["one_step"]["fit_percent"] > 90
    text = (report / "report.md").read_text()
    assert (
        "paper" in text
        and "RMS reduction" in text
        and "vs ARX-OE" in text
        and "fig14_apc-step.png" in text
    )
    # the generalization suite on the models just written, at held-out seeds
    assert "## Generalization suite" in text and (report / "suite" / "suite.csv").is_file()
    assert (report / "fig15_combined.png").stat().st_size > 10_000
    assert "apc-step" in capsys.readouterr().out


def test_identify_trains_and_times_the_coupled_part(tmp_path, logs, capsys):
    code = main(
        ["identify", *map(str, logs.values()), "-o", str(tmp_path), "--no-baselines", *FAST]
    )
    assert code == 0
    assert load_model(tmp_path / "combined.npz").coupled is not None
    out = capsys.readouterr().out
    assert "MPC (" in out and "APC (" in out and "coupled (" in out


def test_identify_needs_both_training_logs(tmp_path, logs, capsys):
    code = main(
        ["identify", str(logs["mpc-id"]), str(logs["combined"]), "-o", str(tmp_path), *FAST]
    )
    err = capsys.readouterr().err.strip()
    assert code == 2 and "no APC training log" in err and len(err.splitlines()) == 1


def test_identify_bad_log_names_the_file(tmp_path, logs, capsys):
    bad = tmp_path / "broken.log"
    bad.write_text("this is not a candump log\n")
    code = main(["identify", str(logs["mpc-id"]), str(bad), "-o", str(tmp_path / "m"), *FAST])
    assert code == 2 and "broken.log" in capsys.readouterr().err


def test_identify_csv(tmp_path, capsys):
    rng = np.random.default_rng(1)
    u = rng.uniform(0, 5, 400)
    y = np.zeros(400)
    for k in range(1, 400):
        y[k] = 0.9 * y[k - 1] + 0.1 * np.sqrt(u[k - 1])
    path = tmp_path / "d.csv"
    path.write_text("u,y\n" + "".join(f"{a:.5f},{b:.5f}\n" for a, b in zip(u, y, strict=True)))
    code = main(
        [
            "identify",
            "--csv",
            str(path),
            "--u",
            "u",
            "--y",
            "y",
            "--dt",
            "4",
            "--val-csv",
            str(path),
            "-o",
            str(tmp_path / "out"),
            "--hidden",
            "2",
            "--restarts",
            "1",
            "--mode",
            "one_step",
            "--no-progress",
        ]
    )
    assert code == 0
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["val"]["rnn"]["one_step"]["fit_percent"] > 90
    assert (
        metrics["val"]["arx_oe"]["free_run"]["fit_percent"] > 80
    )  # linear OE simulates the sqrt system roughly
    assert load_model(tmp_path / "out" / "model.npz").dt == 4.0
    code = main(
        [
            "identify",
            "--csv",
            str(path),
            "--u",
            "nope",
            "--y",
            "y",
            "--dt",
            "4",
            "-o",
            str(tmp_path),
        ]
    )
    assert code == 2 and "no column 'nope'" in capsys.readouterr().err


def _csv(tmp_path, rows=400, bad_row=None):
    rng = np.random.default_rng(2)
    u = rng.uniform(0, 5, rows)
    y = np.zeros(rows)
    for k in range(1, rows):
        y[k] = 0.9 * y[k - 1] + 0.1 * np.sqrt(u[k - 1])
    lines = [f"{a:.5f},{b:.5f}\n" for a, b in zip(u, y, strict=True)]
    if bad_row is not None:
        lines[bad_row] = f"{u[bad_row]:.5f},nan\n"
    path = tmp_path / "d.csv"
    path.write_text("u,y\n" + "".join(lines))
    return path


CSV_FAST = ["--hidden", "2", "--restarts", "1", "--mode", "one_step"]


@pytest.mark.parametrize("dt", ["nan", "inf", "0", "-1"])
def test_identify_csv_bad_dt_is_one_line(tmp_path, capsys, dt):
    path = _csv(tmp_path)
    code = main(["identify", "--csv", str(path), "--u", "u", "--y", "y", "--dt", dt, "-o", "x"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "--dt" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "x").exists()


def test_identify_csv_non_finite_data_names_file_column_and_row(tmp_path, capsys):
    path = _csv(tmp_path, bad_row=40)
    out = tmp_path / "out"
    code = main(
        ["identify", "--csv", str(path), "--u", "u", "--y", "y", "--dt", "1", "-o", str(out)]
    )
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    assert "d.csv" in err and "'y'" in err and "row 41" in err
    assert not out.exists()


def test_identify_csv_unknown_validation_column_is_one_line(tmp_path, capsys):
    path = _csv(tmp_path)
    args = ["identify", "--csv", str(path), "--u", "u", "--y", "y", "--dt", "1"]
    code = main([*args, "--val-csv", str(path), "--val-y", "z", "-o", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "no column 'z'" in err and len(err.splitlines()) == 1


def test_identify_shows_no_progress_bars_when_stderr_is_not_a_terminal(tmp_path, capsys):
    path = _csv(tmp_path)
    args = ["identify", "--csv", str(path), "--u", "u", "--y", "y", "--dt", "1", *CSV_FAST]
    assert main([*args, "--no-baselines", "-o", str(tmp_path / "o")]) == 0
    err = capsys.readouterr().err
    assert "LM one-step" not in err and "it/s" not in err


def test_identify_help_names_the_logs_it_needs(capsys):
    with pytest.raises(SystemExit):
        main(["identify", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "MPC log and an APC log" in text and "mpc-id and apc-id" in text
    assert "eleven presets" in text and "eight" not in text and "%%" not in text


def test_oil_temperature_and_unit_flags_need_simulate_and_distinct_bands(tmp_path, capsys):
    log = tmp_path / "x.log"
    log.write_text("")
    code = main(["identify", str(log), "-o", str(tmp_path / "m"), "--oil-temp", "90"])
    err = capsys.readouterr().err.strip()
    assert code != 0 and "--oil-temp and --plant-params go with --simulate" in err
    code = main(
        [
            "identify",
            "--simulate",
            "-o",
            str(tmp_path / "m"),
            "--oil-temp",
            "40",
            "--oil-temp",
            "40",
        ]
    )
    err = capsys.readouterr().err.strip()
    assert code != 0 and "--oil-temp given twice" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "m").exists()
