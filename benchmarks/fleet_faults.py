"""Fleet fault tolerance through the command line: a killed worker, then Ctrl-C and --resume.

1. ``rig fleet FLEET -o A --workers 2``; once the first task's part is on disk, one worker
   process is killed (SIGKILL). The run must finish with every task, and its result table
   must be byte-identical to a serial run's (``--workers 0``, directory S).
2. ``rig fleet FLEET -o B --workers 2``, interrupted by SIGINT (Ctrl-C) after two parts;
   then ``rig fleet FLEET -o B --resume``: no finished task may run again (their part files
   keep their modification times) and the final table must equal S's.

    .venv/bin/python benchmarks/fleet_faults.py [--units N]
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil

FLEET = """
units = {units}
seed = 4
oil_temps_c = [40.0]
experiments = ["apc-step", "combined"]
[params."apc.sol_coil_resistance_ohm"]
tolerance_percent = 5
[params."apc.return_spring_preload_n"]
tolerance_percent = 5
"""


def rig(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "rig", "fleet", *args], stderr=subprocess.PIPE)


def parts(out: Path) -> dict[str, int]:
    return {p.name: p.stat().st_mtime_ns for p in (out / "parts").glob("*.parquet")}


def wait_parts(out: Path, n: int, proc: subprocess.Popen) -> None:
    while len(parts(out)) < n if (out / "parts").exists() else True:
        if proc.poll() is not None:
            raise SystemExit(f"rig fleet ended early: {proc.stderr.read().decode()}")
        time.sleep(0.2)


def workers_of(proc: subprocess.Popen) -> list[psutil.Process]:
    """The embedded cluster's worker processes (children running distributed's worker)."""
    kids = psutil.Process(proc.pid).children(recursive=True)
    return [
        k
        for k in kids
        if "multiprocessing" in " ".join(k.cmdline()) and "spawn_main" in " ".join(k.cmdline())
    ]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--units", type=int, default=8)
    args = parser.parse_args()
    ok = True
    with tempfile.TemporaryDirectory(prefix="fleet-faults-") as tmp:
        root = Path(tmp)
        fleet = root / "fleet.toml"
        fleet.write_text(FLEET.format(units=args.units))
        serial = root / "S"
        assert rig(str(fleet), "-o", str(serial), "--workers", "0").wait() == 0
        reference = (serial / "results.parquet").read_bytes()

        out = root / "A"
        proc = rig(str(fleet), "-o", str(out), "--workers", "2")
        wait_parts(out, 1, proc)
        victims = workers_of(proc)
        victim = victims[0]
        print(
            f"killing worker pid {victim.pid} ({len(victims)} workers) "
            f"after {len(parts(out))} parts"
        )
        victim.send_signal(signal.SIGKILL)
        rc = proc.wait()
        same = rc == 0 and (out / "results.parquet").read_bytes() == reference
        print(
            f"killed worker: rc {rc}, {len(parts(out))} of {args.units} parts, "
            f"table equals serial: {same}"
        )
        ok &= same

        out = root / "B"
        proc = rig(str(fleet), "-o", str(out), "--workers", "2")
        wait_parts(out, 2, proc)
        proc.send_signal(signal.SIGINT)
        rc = proc.wait()
        before = parts(out)
        print(f"Ctrl-C: rc {rc}, {len(before)} parts kept")
        resumed = subprocess.run(
            [sys.executable, "-m", "rig", "fleet", str(fleet), "-o", str(out), "--resume"],
            capture_output=True,
            text=True,
        )
        after = parts(out)
        repeated = [k for k, v in before.items() if after.get(k) != v]
        same = resumed.returncode == 0 and (out / "results.parquet").read_bytes() == reference
        print(f"--resume: {resumed.stdout.strip()}")
        print(f"finished tasks repeated: {len(repeated)}; table equals serial: {same}")
        ok &= same and not repeated
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
