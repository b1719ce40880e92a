"""Lockstep throughput over the bus: simulated seconds per wall second (bar: >= 20x).

Starts a private loopback hub, ``rig tcu --clock lockstep`` and (unless
``--no-logger``) ``rig log`` as separate processes, then sends a profile with
:class:`rig.excite.Exciter` from this process for each ``--window`` and prints
one line per run. ``--window 1`` is strict ping-pong: one command, one answer.

    .venv/bin/python benchmarks/lockstep_throughput.py --duration 60 --window 1 8
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import tempfile
import time
from pathlib import Path

from rig.bus import open_bus
from rig.campaign import Supervisor
from rig.excite import Exciter
from rig.profiles import build_profile

BAR = 20.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--profile", default="multisine", help="profile or preset (default: multisine)")
    parser.add_argument("--duration", type=float, default=60.0, help="simulated seconds per run (default: 60)")
    parser.add_argument("--window", type=int, nargs="+", default=[1, 8], help="lockstep windows to run")
    parser.add_argument("--no-logger", action="store_true", help="run without rig log on the bus")
    args = parser.parse_args()
    profile = build_profile(args.profile, duration=args.duration)
    with tempfile.TemporaryDirectory(prefix="rig-bench-") as tmp:
        os.environ["RIG_STATE_DIR"] = tmp  # a private bus, not the user's `rig bus up`
        with Supervisor() as sup:
            hub = sup.start("hub", [sys.executable, "-m", "rig.bus.hub", "--port", "0"],
                            ready=r"listening on \S+:\d+")
            address = re.search(r"listening on (\S+:\d+)", hub.ready_line).group(1)
            bus_args = ["-i", "rig_hub", "-c", address]
            if not args.no_logger:
                sup.start_rig("rig log", ["log", *bus_args, "-o", str(Path(tmp) / "bench.log")])
            sup.start_rig("rig tcu", ["tcu", *bus_args, "--clock", "lockstep", "--seed", "1"])
            with open_bus(None, interface="rig_hub", channel=address) as bus:
                exciter = Exciter(bus)
                print(f"profile {profile.name}, {len(profile.t)} steps ({profile.duration:.0f} s simulated), "
                      f"logger {'off' if args.no_logger else 'on'}, load average {os.getloadavg()[0]:.2f}, "
                      f"{os.cpu_count()} CPUs")
                print(f"{'window':>6} {'wall s':>8} {'us/step':>8} {'speed':>8}  bar {BAR:.0f}x")
                for window in args.window:
                    started = time.perf_counter()
                    result = exciter.run(profile, clock="lockstep", window=window, progress=False)
                    wall = time.perf_counter() - started
                    verdict = "ok" if result.speed >= BAR else "BELOW BAR"
                    print(f"{window:>6} {wall:>8.2f} {1e6 * wall / result.steps:>8.0f} "
                          f"{result.speed:>7.1f}x  {verdict}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
