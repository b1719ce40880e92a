"""``rig fleet``: the fleet file, reproducible draws, the embedded cluster, resume, faults."""

from __future__ import annotations

import os
import signal
import sys

import cloudpickle
import numpy as np
import pyarrow.parquet as pq
import pytest

from rig.cli import main
from rig.errors import ConfigError
from rig.fleet.engine import run_tasks
from rig.fleet.run import run_fleet
from rig.fleet.spec import parse_fleet, read_fleet
from rig.fleet.store import RESULTS, UNITS, RunDir
from rig.fleet.tasks import COLUMNS, make_tasks, run_task, task_key

# Functions of this module run on the embedded cluster's workers, which cannot import it.
cloudpickle.register_pickle_by_value(sys.modules[__name__])

SPEC = """
units = {units}
seed = 11
oil_temps_c = [40.0, 60.0]
experiments = [{{name = "short", csv = "short.csv"}}]

[params."apc.sol_coil_resistance_ohm"]
tolerance_percent = 5

[params."oil.entrained_air_percent"]
nominal = 0.5
tolerance = 0.4
distribution = "uniform"
"""


def write_fleet(tmp_path, units=3, text=None):
    """A small fleet: a 3 s SOL staircase (an APC experiment), two temperatures."""
    t = np.arange(300) * 0.01
    sol = np.where((t // 0.5) % 2 == 0, 30.0, 80.0)
    rows = ["t,pcsv_duty,sol_duty"] + [f"{a:.2f},10.0,{b:.1f}" for a, b in zip(t, sol, strict=True)]
    (tmp_path / "short.csv").write_text("\n".join(rows) + "\n")
    path = tmp_path / "fleet.toml"
    path.write_text(text if text is not None else SPEC.format(units=units))
    return path


def test_draws_depend_on_the_unit_and_seed_only(tmp_path):
    few = read_fleet(write_fleet(tmp_path, units=3))
    many = read_fleet(write_fleet(tmp_path, units=50))
    assert [few.unit_overrides(u) for u in range(3)] == [many.unit_overrides(u) for u in range(3)]
    assert few.unit_overrides(0) != few.unit_overrides(1)
    other = parse_fleet(few.text.replace("seed = 11", "seed = 12"), base=tmp_path)
    assert other.unit_overrides(0) != few.unit_overrides(0)
    draws = np.array(
        [many.unit_overrides(u)["oil.entrained_air_percent"] for u in range(many.units)]
    )
    assert np.all((draws >= 0.1) & (draws <= 0.9))


def test_small_fleet_on_the_embedded_cluster_equals_the_serial_run(tmp_path):
    spec = read_fleet(write_fleet(tmp_path))
    serial = run_fleet(spec, tmp_path / "serial", workers=0)
    cluster = run_fleet(spec, tmp_path / "cluster", workers=2)
    assert serial.tasks == cluster.tasks == 6 and cluster.stats.ran == 6
    table = pq.read_table(tmp_path / "cluster" / RESULTS)
    assert table.column_names == list(COLUMNS) and table.num_rows == 6
    assert sorted(set(table.column("oil_temp_c").to_pylist())) == [40.0, 60.0]
    assert set(table.column("kind").to_pylist()) == {"apc"}
    assert all(np.isfinite(v) for v in table.column("one_step_p99_abs").to_pylist())
    for name in (RESULTS, UNITS):
        assert (tmp_path / "serial" / name).read_bytes() == (
            tmp_path / "cluster" / name
        ).read_bytes()
    report = (tmp_path / "cluster" / "report.md").read_text()
    assert "meets one-step p99 <= 0.2 bar" in report and "apc.sol_coil_resistance_ohm" in report
    assert (tmp_path / "cluster" / "hist_rnn_40C.png").stat().st_size > 0


def test_the_same_tasks_run_on_an_existing_cluster(tmp_path):
    from distributed import LocalCluster

    spec = read_fleet(write_fleet(tmp_path, units=1))
    serial = run_fleet(spec, tmp_path / "serial", workers=0)
    with LocalCluster(
        n_workers=1, threads_per_worker=1, host="127.0.0.1", dashboard_address="127.0.0.1:0"
    ) as cluster:
        remote = run_fleet(spec, tmp_path / "remote", scheduler=cluster.scheduler_address)
    assert remote.stats.ran == serial.stats.ran == 2
    assert (tmp_path / "remote" / RESULTS).read_bytes() == (
        tmp_path / "serial" / RESULTS
    ).read_bytes()


def test_resume_repeats_no_finished_task(tmp_path):
    spec = read_fleet(write_fleet(tmp_path))
    out = tmp_path / "run"
    first = run_fleet(spec, out, workers=0)
    parts = sorted((out / "parts").glob("*.parquet"))
    assert first.stats.ran == len(parts) == 6
    before = {p.name: p.stat().st_mtime_ns for p in parts}
    parts[2].unlink()
    with pytest.raises(ConfigError, match="--resume"):
        run_fleet(spec, out, workers=0)
    again = run_fleet(spec, out, workers=0, resume=True)
    assert again.stats.ran == 1 and again.skipped == 5
    after = {p.name: p.stat().st_mtime_ns for p in (out / "parts").glob("*.parquet")}
    assert {k: v for k, v in after.items() if k != parts[2].name} == {
        k: v for k, v in before.items() if k != parts[2].name
    }
    with pytest.raises(ConfigError, match="another fleet file"):
        run_fleet(
            parse_fleet(spec.text.replace("seed = 11", "seed = 5"), base=tmp_path), out, resume=True
        )


def test_an_interrupted_run_keeps_every_finished_task(tmp_path):
    spec = read_fleet(write_fleet(tmp_path))
    store = RunDir(tmp_path / "run", spec, "evaluate", resume=False)
    tasks = make_tasks(spec, "evaluate")
    calls = []

    def interrupted(task):
        if len(calls) == 3:
            raise KeyboardInterrupt
        calls.append(task_key(task))
        return run_task(task)

    with pytest.raises(KeyboardInterrupt):
        run_tasks(tasks, [task_key(t) for t in tasks], interrupted, store.write_part, workers=0)
    assert store.done() == set(calls)
    resumed = run_fleet(spec, tmp_path / "run", workers=0, resume=True)
    assert resumed.skipped == 3 and resumed.stats.ran == 3


def _dies_once(task):
    """Kills its worker process on the first try of unit 1 at 60 C (a marker file remembers)."""
    marker = task["marker"]
    if task["unit"] == 1 and task["oil_temp_c"] == 60.0 and not os.path.exists(marker):
        open(marker, "w").close()
        os.kill(os.getpid(), signal.SIGKILL)
    return run_task(task)


def test_a_worker_killed_mid_task_loses_no_result(tmp_path):
    spec = read_fleet(write_fleet(tmp_path))
    store = RunDir(tmp_path / "run", spec, "evaluate", resume=False)
    tasks = [{**t, "marker": str(tmp_path / "killed")} for t in make_tasks(spec, "evaluate")]
    stats = run_tasks(tasks, [task_key(t) for t in tasks], _dies_once, store.write_part, workers=2)
    assert (tmp_path / "killed").exists()
    assert stats.ran == 6 and len(store.done()) == 6


@pytest.mark.parametrize(
    ("change", "key"),
    [
        (("seed = 11", "seed = -1"), "seed"),
        (("units = 3", "unitz = 3"), "unitz"),
        (("units = 3\n", ""), "units"),
        (
            ("apc.sol_coil_resistance_ohm", "apc.sol_coil_resistanse_ohm"),
            "params.apc.sol_coil_resistanse_ohm",
        ),
        (
            ('distribution = "uniform"', 'distribution = "gauss"'),
            "params.oil.entrained_air_percent.distribution",
        ),
        (("nominal = 0.5", "nominal = 11.0"), "params.oil.entrained_air_percent.nominal"),
        (("tolerance = 0.4", "tolerance = 0.7"), "params.oil.entrained_air_percent"),
        (
            ("tolerance = 0.4", "tolerance = 0.4\nspread = 1"),
            "params.oil.entrained_air_percent.spread",
        ),
        (("[40.0, 60.0]", "[40.0, 160.0]"), "oil_temps_c[1]"),
        (('csv = "short.csv"', 'csv = "missing.csv"'), "experiments[0].csv"),
        (("{name", '"mpc-fast", {name'), "experiments[0]"),
        (("seed = 11", "seed = 11\n[[["), "not valid TOML"),
    ],
)
def test_a_bad_fleet_file_is_one_line_naming_the_key(tmp_path, capsys, change, key):
    text = SPEC.format(units=3).replace(*change)
    path = write_fleet(tmp_path, text=text)
    assert main(["fleet", str(path), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("rig fleet: error:") and key in err, err
    assert not (tmp_path / "out").exists()


def test_the_file_is_bounded_before_parsing(tmp_path, capsys):
    path = write_fleet(tmp_path, text="units = 1\nseed = 1\n#" + "x" * (1 << 20))
    assert main(["fleet", str(path), "-o", str(tmp_path / "out")]) == 2
    assert "larger than" in capsys.readouterr().err
    deep = "units = 1\nseed = 1\nparams = " + "[" * 10 + "]" * 10 + "\n"
    with pytest.raises(ConfigError, match="deeper"):
        parse_fleet(deep)
