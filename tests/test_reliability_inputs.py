"""Malformed and truncated files given to every command that reads them.

Every case must end the command with a non-zero exit code, no traceback and one error
line, ``rig CMD: error: ...`` naming the file, as the last line on stderr. Before it
there may only be the command's journal-style progress lines (``INFO name: ...``);
every case where the file is bad from its first byte has the error line alone. The commands run in
this
process through :func:`rig.cli.main` (a process start costs 5-15 s on a loaded
machine with torch imported); :func:`test_bad_input_in_a_real_process` repeats
one case per command as a separate process.
"""

from __future__ import annotations

import io
import json
import logging
import os
import random
import re
import signal
import subprocess
import sys
import traceback
from collections.abc import Callable
from pathlib import Path

import can
import numpy as np
import pytest
import tomllib
from benchmark_scripts import load_benchmark

import rig
from rig.cli import main
from rig.codec import Codec
from rig.ident import save_model
from rig.logio.writers import open_writer
from rig.plant import simulate
from rig.plant.params import DEFAULT_PARAMS_PATH
from rig.profiles import build_profile

flood = load_benchmark("flood")

#: Longest a command may take on a bad input before the case fails (s).
CASE_TIMEOUT = 30


# -- the files -----------------------------------------------------------------------


def experiment_frames(steps: int = 300) -> list[can.Message]:
    """A lockstep experiment as the rig records it: status, then command and answer per step."""
    codec = Codec()
    profile = build_profile("mpc-step", duration=steps / 100)
    result = simulate(profile, seed=1)
    frames = [codec.encode("TCU_Status", {"Clock_Mode": 1})]
    for k in range(len(result.t)):
        frames.append(
            codec.encode(
                "HIL_DutyCmd",
                {
                    "PCSV_Duty": round(float(result.pcsv_duty[k]), 2),
                    "SOL_Duty": round(float(result.sol_duty[k]), 2),
                    "Cmd_Tick": k,
                },
            )
        )
        frames.append(
            codec.encode(
                "TCU_Pressure",
                {
                    "P_Eff": float(result.p_eff[k]),
                    "P_Line": float(result.p_line[k]),
                    "Step_Tick": k,
                },
            )
        )
    for i, frame in enumerate(frames):
        frame.timestamp = 1_700_000_000.0 + 0.005 * i
        frame.channel = "vcan0"
    return frames


def write_log(path: Path, frames: list[can.Message]) -> Path:
    writer = open_writer(path)
    for frame in frames:
        writer.on_message_received(frame)
    writer.stop()
    return path


def truncated(source: Path, path: Path, fraction: float = 0.6) -> Path:
    """``source`` cut at ``fraction`` of its size, in the middle of a record."""
    data = source.read_bytes()
    cut = int(len(data) * fraction)
    if source.suffix in (".log", ".asc", ".csv"):
        while data[cut - 1 : cut] in (b"\n", b" "):  # never at a line or field boundary
            cut -= 1
    path.write_bytes(data[:cut])
    return path


def random_bytes(path: Path, size: int = 4096, seed: int = 0) -> Path:
    path.write_bytes(random.Random(seed).randbytes(size))
    return path


def text(path: Path, content: str) -> Path:
    path.write_text(content)
    return path


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    """One directory of good reference files and every bad file, made once."""
    d = tmp_path_factory.mktemp("inputs")
    frames = experiment_frames()
    good = {
        suffix: write_log(d / f"good{suffix}", frames)
        for suffix in (".log", ".blf", ".asc", ".csv", ".mf4")
    }
    models = flood.write_models(d / "models")
    combined = models / "combined.npz"
    f: dict[str, Path] = {"good.log": good[".log"], "models": models, "combined.npz": combined}

    # logs
    f["empty.log"] = text(d / "empty.log", "")
    for suffix in (".log", ".blf", ".asc", ".csv", ".mf4"):
        f[f"random{suffix}"] = random_bytes(d / f"random{suffix}")
        f[f"truncated{suffix}"] = truncated(good[suffix], d / f"truncated{suffix}")
    f["wrong_suffix.txt"] = d / "wrong_suffix.txt"
    f["wrong_suffix.txt"].write_bytes(good[".log"].read_bytes())
    f["missing.log"] = d / "missing.log"
    f["dir.log"] = d / "dir.log"
    f["dir.log"].mkdir()
    f["json.log"] = text(d / "json.log", json.dumps({"frames": [1, 2, 3]}))
    foreign = [
        can.Message(
            timestamp=1_700_000_000 + i * 0.01,
            arbitration_id=0x400 + i % 8,
            data=bytes(8),
            is_extended_id=False,
            channel="vcan0",
        )
        for i in range(200)
    ]
    f["foreign_only.log"] = write_log(d / "foreign_only.log", foreign)

    # models
    f["empty.npz"] = text(d / "empty.npz", "")
    f["random.npz"] = random_bytes(d / "random.npz")
    f["truncated.npz"] = truncated(combined, d / "truncated.npz", 0.5)
    np.savez(d / "wrong_arrays.npz", a=np.zeros(3), b=np.ones((2, 2)))
    f["wrong_arrays.npz"] = d / "wrong_arrays.npz"
    with np.load(combined) as npz:
        arrays = {name: npz[name] for name in npz.files}
    shapes = dict(arrays)
    first_matrix = next(name for name, value in arrays.items() if value.ndim == 2)
    shapes[first_matrix] = arrays[first_matrix][:, :-1]  # one delay tap short
    np.savez(d / "wrong_shapes.npz", **shapes)
    f["wrong_shapes.npz"] = d / "wrong_shapes.npz"
    np.savez(d / "pickled.npz", **{**arrays, "extra": np.array([{"x": 1}], dtype=object)})
    f["pickled.npz"] = d / "pickled.npz"
    f["json.npz"] = text(d / "json.npz", json.dumps({"kind": "combined", "parts": {}}))
    save_model(flood.paper_order_model().mpc, d / "mpc_only.npz")
    f["mpc_only.npz"] = d / "mpc_only.npz"
    (bad_dir := d / "bad_models").mkdir()
    random_bytes(bad_dir / "combined.npz")
    f["bad_models"] = bad_dir
    f["missing.npz"] = d / "missing.npz"

    # plant parameters (an empty file is a valid empty set of overrides)
    shipped = DEFAULT_PARAMS_PATH.read_text()
    f["random.toml"] = random_bytes(d / "random.toml")
    f["truncated.toml"] = d / "truncated.toml"
    f["truncated.toml"].write_text(shipped[: shipped.index("=", len(shipped) // 2) + 1] + " ")
    f["unknown_key.toml"] = text(d / "unknown_key.toml", "[mpc]\nno_such_parameter = 1.0\n")
    f["unknown_section.toml"] = text(d / "unknown_section.toml", "[gearbox]\nratio = 3.0\n")
    section, values = next(iter(tomllib.loads(shipped).items()))
    key = next(name for name, value in values.items() if isinstance(value, float))
    f["string_value.toml"] = text(d / "string_value.toml", f'[{section}]\n{key} = "high"\n')
    f["negative.toml"] = text(d / "negative.toml", f"[{section}]\n{key} = -5.0\n")
    f["json.toml"] = text(d / "json.toml", json.dumps({section: {key: 1.0}}))
    f["missing.toml"] = d / "missing.toml"
    f["deep.toml"] = text(d / "deep.toml", "x = " + "[" * 100_000 + "]" * 100_000 + "\n")
    f["huge.toml"] = text(d / "huge.toml", f"[{section}]\n" + "# padding\n" * 200_000)
    f["nan.toml"] = text(d / "nan.toml", f"[{section}]\n{key} = nan\n")
    f["inf.toml"] = text(d / "inf.toml", f"[{section}]\n{key} = -inf\n")

    # profile CSV
    f["empty.csv"] = text(d / "empty.csv", "")
    f["random_profile.csv"] = random_bytes(d / "random_profile.csv")
    f["no_columns.csv"] = text(d / "no_columns.csv", "time,duty\n0,10\n1,20\n")
    f["not_a_number.csv"] = text(
        d / "not_a_number.csv", "t,pcsv_duty,sol_duty\n0,10,50\n1,ten,50\n"
    )
    f["nan.csv"] = text(d / "nan.csv", "t,pcsv_duty,sol_duty\n0,10,50\n1,nan,50\n")
    f["out_of_range.csv"] = text(
        d / "out_of_range.csv", "t,pcsv_duty,sol_duty\n0,10,50\n1,20,150\n"
    )
    f["backwards.csv"] = text(
        d / "backwards.csv", "t,pcsv_duty,sol_duty\n0,10,50\n1,20,50\n0.5,20,50\n"
    )
    f["truncated_profile.csv"] = text(
        d / "truncated_profile.csv", "t,pcsv_duty,sol_duty\n0,10,50\n1,20,50\n2,2"
    )
    f["one_row.csv"] = text(d / "one_row.csv", "t,pcsv_duty,sol_duty\n0,10,50\n")
    f["missing.csv"] = d / "missing.csv"
    f["out"] = d / "out"
    f["out"].mkdir()
    return f


# -- the commands ---------------------------------------------------------------------

BAD_LOGS = [
    "empty.log",
    "random.log",
    "random.blf",
    "random.asc",
    "random.csv",
    "random.mf4",
    "truncated.log",
    "truncated.blf",
    "truncated.asc",
    "truncated.csv",
    "truncated.mf4",
    "wrong_suffix.txt",
    "missing.log",
    "dir.log",
    "json.log",
]
TORN_TEXT_LOGS = ("truncated.log", "truncated.asc", "truncated.csv")
BAD_MODELS = [
    "empty.npz",
    "random.npz",
    "truncated.npz",
    "wrong_arrays.npz",
    "wrong_shapes.npz",
    "pickled.npz",
    "json.npz",
    "mpc_only.npz",
    "bad_models",
    "missing.npz",
]
BAD_PARAMS = [
    "random.toml",
    "truncated.toml",
    "unknown_key.toml",
    "unknown_section.toml",
    "string_value.toml",
    "negative.toml",
    "json.toml",
    "missing.toml",
    "deep.toml",
    "huge.toml",
    "nan.toml",
    "inf.toml",
]
BAD_PROFILES = [
    "empty.csv",
    "random_profile.csv",
    "no_columns.csv",
    "not_a_number.csv",
    "nan.csv",
    "out_of_range.csv",
    "backwards.csv",
    "truncated_profile.csv",
    "one_row.csv",
    "missing.csv",
]

Argv = Callable[[dict[str, Path], Path], list[str]]


def has_command(name: str) -> bool:
    return (Path(rig.__file__).parent / "subparsers" / f"{name}.py").is_file()


COMMANDS: dict[str, Argv] = {
    "identify": lambda f, bad: [
        "identify",
        str(bad),
        "-o",
        str(f["out"] / "identified"),
        "--no-progress",
    ],
    "observe --log": lambda f, bad: ["observe", "--log", str(bad), "--models", str(f["models"])],
    "replay": lambda f, bad: ["replay", str(bad), "-i", "virtual", "--speed", "1000"],
    "export": lambda f, bad: ["export", str(bad), "-o", str(f["out"] / "export.csv")],
    "observe --models (offline)": lambda f, bad: [
        "observe",
        "--log",
        str(f["good.log"]),
        "--models",
        str(bad),
    ],
    "observe --models (live)": lambda f, bad: ["observe", "-i", "virtual", "--models", str(bad)],
    "simulate --plant-params": lambda f, bad: [
        "simulate",
        "const",
        "--duration",
        "0.1",
        "--plant-params",
        str(bad),
        "-o",
        str(f["out"] / "sim.csv"),
    ],
    "tcu --plant-params": lambda f, bad: [
        "tcu",
        "-i",
        "virtual",
        "--clock",
        "lockstep",
        "--plant-params",
        str(bad),
    ],
    "simulate csv --file": lambda f, bad: [
        "simulate",
        "csv",
        "--file",
        str(bad),
        "-o",
        str(f["out"] / "sim.csv"),
    ],
    "identify --csv": lambda f, bad: [
        "identify",
        "--csv",
        str(bad),
        "--u",
        "pcsv_duty",
        "--y",
        "sol_duty",
        "--dt",
        "0.01",
        "-o",
        str(f["out"] / "identified_csv"),
        "--no-progress",
    ],
}

CASES = (
    [
        (command, bad)
        for command in ("identify", "observe --log", "replay", "export")
        for bad in BAD_LOGS
        # rig export keeps the frames before a torn last record of a text log (what a
        # SIGKILL or a power cut leaves), with one warning: see the test below
        if not (command == "export" and bad in TORN_TEXT_LOGS)
    ]
    + [("identify", "foreign_only.log"), ("observe --log", "foreign_only.log")]
    + [
        (command, bad)
        for command in ("observe --models (offline)", "observe --models (live)")
        for bad in BAD_MODELS
    ]
    + [
        (command, bad)
        for command in ("simulate --plant-params", "tcu --plant-params")
        for bad in BAD_PARAMS
    ]
    + [
        (command, bad)
        for command in ("simulate csv --file", "identify --csv")
        for bad in BAD_PROFILES
    ]
)


class _Timeout(Exception):
    pass


def run_in_process(argv: list[str], timeout: float = CASE_TIMEOUT) -> tuple[int, str]:
    """``rig ARGV`` through :func:`rig.cli.main`: (exit code, stderr); an escaping exception is a
    traceback."""
    stderr = io.StringIO()
    root = logging.getLogger()
    saved_handlers, saved_level = root.handlers[:], root.level
    root.handlers.clear()  # rig.cli configures logging to this run's stderr
    saved_stderr, sys.stderr = sys.stderr, stderr

    def expire(signum, frame):
        raise _Timeout(f"rig {' '.join(argv)} still running after {timeout:g} s")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.alarm(int(timeout))
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    except BaseException:
        stderr.write(traceback.format_exc())
        code = 1
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
        sys.stderr = saved_stderr
        for handler in root.handlers:
            handler.close()
        root.handlers[:] = saved_handlers
        root.setLevel(saved_level)
    return code, stderr.getvalue()


PROGRESS = re.compile(r"^(INFO|WARNING) [\w.]+: ")
#: Files that are bad from their first byte: the error is the only line.
BAD_FROM_THE_START = {
    "empty.log",
    "random.log",
    "random.blf",
    "random.asc",
    "random.csv",
    "random.mf4",
    "wrong_suffix.txt",
    "missing.log",
    "dir.log",
    "json.log",
    *BAD_MODELS,
    *BAD_PARAMS,
    "empty.csv",
    "random_profile.csv",
    "no_columns.csv",
    "missing.csv",
}


def check_one_line_error(command: str, bad: Path, code: int, stderr: str) -> None:
    assert "Traceback" not in stderr, stderr
    assert code != 0, f"rig {command} accepted {bad.name}: exit 0, stderr {stderr!r}"
    lines = stderr.strip().splitlines()
    name = command.split()[0]
    errors = [line for line in lines if line.startswith(f"rig {name}: error: ")]
    assert len(errors) == 1 and lines[-1] == errors[0], (
        f"rig {command} on {bad.name}: not one error line last:\n{stderr}"
    )
    assert bad.name in errors[0], f"the error does not name the file {bad.name}: {errors[0]}"
    progress = lines[:-1]
    assert all(PROGRESS.match(line) for line in progress), f"rig {command} on {bad.name}:\n{stderr}"
    if bad.name in BAD_FROM_THE_START:
        assert not progress, f"rig {command} on {bad.name}: more than the error line:\n{stderr}"


@pytest.mark.parametrize(("command", "bad"), CASES, ids=[f"{c}-{b}" for c, b in CASES])
def test_bad_input_is_a_one_line_error(files, command: str, bad: str) -> None:
    name = command.split()[0]
    if not has_command(name):
        pytest.skip(f"`rig {name}` is not in this tree yet (rig/subparsers/{name}.py)")
    path = files[bad]
    code, stderr = run_in_process(COMMANDS[command](files, path))
    check_one_line_error(command, path, code, stderr)


@pytest.mark.parametrize("bad", TORN_TEXT_LOGS)
def test_export_keeps_the_frames_before_a_torn_record_with_one_warning(files, bad: str) -> None:
    code, stderr = run_in_process(COMMANDS["export"](files, files[bad]))
    warnings = [line for line in stderr.splitlines() if line.startswith("WARNING")]
    assert code == 0, stderr
    assert len(warnings) == 1 and "torn record" in warnings[0], stderr
    assert str(files[bad]) in warnings[0], stderr
    assert "Traceback" not in stderr


REAL_PROCESS_CASES = [
    ("identify", "truncated.log"),
    ("observe --log", "random.blf"),
    ("replay", "truncated.blf"),
    ("export", "truncated.blf"),
    ("observe --models (live)", "wrong_shapes.npz"),
    ("simulate --plant-params", "truncated.toml"),
    ("tcu --plant-params", "negative.toml"),
    ("simulate csv --file", "truncated_profile.csv"),
]


def test_bad_input_in_a_real_process(files) -> None:
    """One case per command as its own ``python -m rig`` process, all at once (within a timeout)."""
    cases = [(c, b) for c, b in REAL_PROCESS_CASES if has_command(c.split()[0])]
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    running = [
        (
            command,
            files[bad],
            subprocess.Popen(
                [sys.executable, "-m", "rig", *COMMANDS[command](files, files[bad])],
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                text=True,
                env=env,
                start_new_session=True,
            ),
        )
        for command, bad in cases
    ]
    failures = []
    try:
        for command, path, process in running:
            _, stderr = process.communicate(timeout=CASE_TIMEOUT)
            try:
                check_one_line_error(command, path, process.returncode, stderr)
            except AssertionError as exc:
                failures.append(str(exc).splitlines()[0])
    finally:
        for _, _, process in running:
            if process.poll() is None:
                os.killpg(process.pid, signal.SIGKILL)
                process.wait()
    assert not failures, "\n".join(failures)
