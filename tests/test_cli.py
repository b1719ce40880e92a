"""rig.cli: a command imports only its subcommand module, which imports its heavy ones when run."""

from __future__ import annotations

import json
import os
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

from rig import subparsers
from rig.cli import build_parser, invoked_subcommand, subcommand_names

HEAVY = ("torch", "matplotlib", "numba", "scipy", "cantools", "tqdm", "rig.plant", "rig.codec")

PROBE = r"""
import json, sys
from rig.cli import build_parser, invoked_subcommand
watched, argv = sys.argv[1].split(","), sys.argv[2:]
build_parser(only=invoked_subcommand(argv)).parse_args(argv)
print(json.dumps(sorted(name for name in watched if name in sys.modules)))
"""


def loaded_when_parsing(argv: list[str], watched: tuple[str, ...]) -> list[str]:
    """Which of ``watched`` a fresh interpreter has loaded after parsing ``rig ARGV``."""
    done = subprocess.run(
        [sys.executable, "-c", PROBE, ",".join(watched), *argv],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def test_every_module_is_a_subcommand_of_its_name(capsys: pytest.CaptureFixture[str]) -> None:
    assert {"bus", "campaign", "excite", "log", "tcu"} <= set(subcommand_names())
    for name in subcommand_names():
        with pytest.raises(SystemExit) as exited:
            build_parser(only=name).parse_args([name, "--help"])
        assert exited.value.code == 0
        assert capsys.readouterr().out.startswith(f"usage: rig {name} ")


def test_a_module_named_with_an_underscore_is_a_helper_not_a_subcommand() -> None:
    modules = {info.name for info in pkgutil.iter_modules(subparsers.__path__)}
    assert "_lockstep" in modules
    assert subcommand_names() == sorted(name for name in modules if not name.startswith("_"))
    assert invoked_subcommand(["_lockstep", "--help"]) is None


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["tcu", "--clock", "lockstep"], "tcu"),
        (["-v", "log", "-o", "x.log"], "log"),
        (["-vv", "--verbose", "bus", "status"], "bus"),
        (["--help"], None),
        (["--version"], None),
        (["tcuu"], None),
        ([], None),
    ],
)
def test_invoked_subcommand(argv: list[str], expected: str | None) -> None:
    assert invoked_subcommand(argv) == expected


@pytest.mark.parametrize(
    "argv",
    [
        ["tcu"],
        ["log", "-o", "x.log"],
        ["excite", "const"],
        ["campaign", "-o", "out"],
        ["bus", "status"],
    ],
)
def test_parsing_a_bus_command_loads_none_of_the_heavy_modules(argv: list[str]) -> None:
    assert loaded_when_parsing(argv, HEAVY) == []


def test_bus_up_and_down_parse_without_python_can() -> None:
    assert loaded_when_parsing(["bus", "up"], ("can", *HEAVY)) == []


@pytest.mark.parametrize("name", ["campaign", "demo"])
def test_help_texts_print_no_doubled_percent(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    """argparse leaves ``%%`` in a description as it is: help texts must say ``%``."""
    with pytest.raises(SystemExit):
        build_parser(only=name).parse_args([name, "--help"])
    assert "%%" not in capsys.readouterr().out


def test_the_campaign_summary_counts_the_presets(capsys: pytest.CaptureFixture[str]) -> None:
    from rig.vocab import CAMPAIGN_ORDER

    with pytest.raises(SystemExit):
        build_parser().parse_args(["--help"])
    listing = " ".join(capsys.readouterr().out.split())
    words = {8: "eight", 11: "eleven"}
    assert f"campaign run the {words[len(CAMPAIGN_ORDER)]} presets" in listing


STUB_PYTHON = """#!/usr/bin/env bash
# stands in for the venv's python: logs `-m TOOL ARGS`, exits with the code in rc/TOOL
echo "$*" >> "$(dirname "$0")/../calls"
tool=$2
exit "$(cat "$(dirname "$0")/../rc/$tool" 2>/dev/null || echo 0)"
"""


def run_tests_with(tmp_path, rc: dict[str, int], *args: str) -> tuple[int, list[str], str]:
    """``scripts/run-tests ARGS`` on a stand-in venv whose tools exit with ``rc``."""
    root = Path(__file__).resolve().parent.parent
    venv = tmp_path / "venv"
    (venv / "bin").mkdir(parents=True)
    (venv / "rc").mkdir()
    python = venv / "bin" / "python"
    python.write_text(STUB_PYTHON)
    python.chmod(0o755)
    for tool, code in rc.items():
        (venv / "rc" / tool).write_text(f"{code}\n")
    stamp = venv / ".rig-installed"
    stamp.touch()
    later = (root / "pyproject.toml").stat().st_mtime + 10
    os.utime(stamp, (later, later))  # bootstrap: already installed
    done = subprocess.run(
        ["bash", str(root / "scripts" / "run-tests"), *args],
        env={**os.environ, "RIG_VENV": str(venv)},
        capture_output=True,
        text=True,
        timeout=60,
    )
    calls = (venv / "calls").read_text().splitlines() if (venv / "calls").exists() else []
    return done.returncode, calls, done.stderr


def test_run_tests_checks_style_then_runs_pytest(tmp_path):
    code, calls, _ = run_tests_with(tmp_path, {}, "-q", "tests/test_cli.py")
    assert code == 0
    assert calls == [
        "-m ruff check .",
        "-m ruff format --check .",
        "-m mypy",
        "-m pytest -n auto --maxprocesses 4 --dist worksteal -q tests/test_cli.py",
    ]


@pytest.mark.parametrize("tool", ["ruff", "mypy"])
def test_run_tests_fails_on_a_style_finding_before_any_test(tmp_path, tool):
    code, calls, _ = run_tests_with(tmp_path, {tool: 1})
    assert code != 0
    assert not any("pytest" in call for call in calls)


def test_run_tests_fails_when_no_test_ran(tmp_path):
    code, calls, stderr = run_tests_with(tmp_path, {"pytest": 5}, "-k", "no_such_test")
    assert (
        code != 0
        and calls[-1] == "-m pytest -n auto --maxprocesses 4 --dist worksteal -k no_such_test"
    )
    assert "pytest collected no tests" in stderr


def test_the_full_parser_loads_no_heavy_package():
    """``rig --help`` builds every subcommand's parser; none may pull in the codec, the
    plant compiler, torch, scipy, matplotlib or Dask (seconds each, minutes under emulation)."""
    code = (
        "import sys\n"
        "from rig.cli import build_parser\n"
        "build_parser()\n"
        "heavy = ('cantools', 'numba', 'torch', 'scipy', 'matplotlib', 'dask')\n"
        "print(' '.join(sorted(m for m in heavy if m in sys.modules)))\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    assert done.stdout.strip() == ""
