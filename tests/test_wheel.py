"""The rig as users and fleet workers install it: a wheel, in a fresh venv, run from elsewhere.

The wheel is built from a copy of the checkout (so the checkout gets no build
debris) and installed without dependencies into a new venv that sees the
running environment's packages (torch included) through a ``.pth`` line: no
download. The commands then run from a directory far from the checkout, with
no ``PYTHONPATH``, so the CAN matrix and the shipped models can only come from
the installed package.
"""

from __future__ import annotations

import json
import os
import shutil
import site
import subprocess
import sys
import sysconfig
from pathlib import Path

import numpy as np
import pytest

from rig.codec import Codec
from rig.logio import open_writer
from rig.plant import simulate
from rig.profiles import build_profile
from rig.vocab import COMMAND, PRESSURE, STATUS, STEP_S

pytestmark = pytest.mark.slow

CHECKOUT = Path(__file__).resolve().parent.parent
#: Not copied for the build: VCS data, venvs, caches, outputs, earlier builds.
IGNORED = shutil.ignore_patterns(
    ".*", "out", "runs", "build", "dist", "*.egg-info", "__pycache__", "*.pyc"
)


def run(argv: list[str], cwd: Path, env: dict[str, str], timeout: float = 300.0):
    done = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, f"{' '.join(argv)}:\n{done.stdout}\n{done.stderr}"
    return done


def write_small_log(path: Path) -> Path:
    """A lockstep candump log of a short APC experiment, answered by the plant."""
    codec = Codec()
    profile = build_profile("apc-step", duration=4.0)
    sim = simulate(profile, seed=1)
    writer = open_writer(path)
    status = codec.encode(STATUS, {"Clock_Mode": 1})  # the TCU's power-up status: lockstep
    status.timestamp = 99.99
    writer.on_message_received(status)
    for k in range(len(profile)):
        command = codec.encode(
            COMMAND,
            {"PCSV_Duty": sim.pcsv_duty[k], "SOL_Duty": sim.sol_duty[k], "Cmd_Tick": k},
        )
        command.timestamp = 100.0 + STEP_S * k
        writer.on_message_received(command)
        answer = codec.encode(
            PRESSURE, {"P_Eff": sim.p_eff[k], "P_Line": sim.p_line[k], "Step_Tick": k}
        )
        answer.timestamp = command.timestamp + 0.004
        writer.on_message_received(answer)
    writer.stop()
    return path


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> tuple[Path, dict[str, str], Path]:
    """``(bin directory, environment, working directory)`` of the wheel installed in a new venv."""
    tmp = tmp_path_factory.mktemp("wheel")
    source = tmp / "source"
    shutil.copytree(CHECKOUT, source, symlinks=True, ignore=IGNORED)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "--disable-pip-version-check",
            "-q",
            "-w",
            str(tmp / "dist"),
            str(source),
        ],
        tmp,
        env,
    )
    (wheel,) = (tmp / "dist").glob("canhil_rig-*.whl")
    venv = tmp / "venv"
    run([sys.executable, "-m", "venv", "--without-pip", str(venv)], tmp, env)
    python = venv / "bin" / "python"
    purelib = Path(
        subprocess.check_output(
            [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            text=True,
        ).strip()
    )
    # The running environment's packages, appended after the venv's own: torch, numpy, cantools
    # ... are reused, while the wheel's `rig` (in the venv's site-packages) comes first. Lines of a
    # .pth file only extend sys.path; the .pth files found there (an editable install's finder)
    # are not run.
    shared = {*site.getsitepackages(), sysconfig.get_paths()["purelib"]}
    (purelib / "rig-test-shared.pth").write_text("\n".join(sorted(shared)) + "\n")
    run(
        [
            sys.executable,
            "-m",
            "pip",
            "--python",
            str(python),
            "install",
            "--no-deps",
            "--no-index",
            "--disable-pip-version-check",
            "-q",
            str(wheel),
        ],
        tmp,
        env,
    )
    elsewhere = tmp / "elsewhere"
    elsewhere.mkdir()
    env["MPLBACKEND"] = "Agg"
    return venv / "bin", env, elsewhere


def test_the_installed_package_holds_its_data(installed):
    bindir, env, cwd = installed
    done = run(
        [
            str(bindir / "python"),
            "-c",
            "import rig; print(rig.__file__); print(rig.DBC_PATH); print(rig.MODELS_DIR)",
        ],
        cwd,
        env,
    )
    module, dbc, models = (Path(line) for line in done.stdout.splitlines())
    venv = bindir.parent
    assert module.is_relative_to(venv), f"rig imported from {module}, not from the wheel"
    assert dbc.is_file() and dbc.is_relative_to(venv)
    assert (models / "combined.npz").is_file() and (models / "baselines").is_dir()


def test_rig_help_simulate_and_observe_a_log_from_another_directory(installed, tmp_path):
    bindir, env, cwd = installed
    rig = str(bindir / "rig")
    helped = run([rig, "--help"], cwd, env)
    for command in ("campaign", "demo", "observe", "simulate", "tcu"):
        assert command in helped.stdout

    out = cwd / "sim.csv"
    run([rig, "simulate", "mpc-step", "--duration", "2", "--no-noise", "-o", str(out)], cwd, env)
    header, *rows = out.read_text().splitlines()
    assert "p_eff" in header and len(rows) == 200

    log = write_small_log(tmp_path / "small.log")
    report = cwd / "report"
    observed = run([rig, "observe", "--log", str(log), "--report", str(report)], cwd, env)
    metrics = json.loads((report / "metrics.json").read_text())
    (per_model,) = metrics.values()
    for mode in ("one_step", "free_run"):
        assert np.isfinite(per_model["rnn"][mode]["rmse"]), observed.stderr
