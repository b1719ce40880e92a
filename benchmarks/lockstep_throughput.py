"""Lockstep throughput over the bus: simulated seconds per wall second (bar: >= 40x).

Starts a private loopback hub, ``rig tcu --clock lockstep`` and (unless
``--no-logger``) ``rig log`` as separate processes, then sends a profile with
:class:`rig.excite.Exciter` from this process for each ``--window`` and prints
one line per run: wall time and the CPU time per step of every process (TCU, hub,
logger, this sender), which shows where the time goes. ``--window 1`` is strict
ping-pong: one command, one answer.

    .venv/bin/python benchmarks/lockstep_throughput.py --duration 60 --window 1 32 [--rt-priority N]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from rig.bus import open_bus
from rig.bus.hub_process import HubProcess
from rig.campaign import Supervisor
from rig.excite import DEFAULT_WINDOW, Exciter
from rig.profiles import build_profile
from rig.tcu.clock import use_realtime_priority
from rig.vocab import Clock

BAR = 40.0


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process, from /proc/PID/stat."""
    with open(f"/proc/{pid}/stat") as stat:
        fields = stat.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--profile", default="multisine", help="profile or preset (default: multisine)"
    )
    parser.add_argument(
        "--duration", type=float, default=60.0, help="simulated seconds per run (default: 60)"
    )
    parser.add_argument(
        "--window",
        type=int,
        nargs="+",
        default=[DEFAULT_WINDOW],
        help="lockstep windows to run (default: the exciter's default)",
    )
    parser.add_argument("--no-logger", action="store_true", help="run without rig log on the bus")
    parser.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        metavar="N",
        help="run rig tcu and this sender under SCHED_FIFO N (default: normal scheduling)",
    )
    args = parser.parse_args()
    profile = build_profile(args.profile, duration=args.duration)
    if args.rt_priority:
        problem = use_realtime_priority(args.rt_priority)
        if problem:
            print(f"warning: {problem}")
    with (
        tempfile.TemporaryDirectory(prefix="rig-bench-") as tmp,
        HubProcess() as hub,
        Supervisor() as sup,
    ):
        bus_args = ["-i", "rig_hub", "-c", hub.channel]
        logger = None
        if not args.no_logger:
            logger = sup.start_rig(
                "rig log", ["log", *bus_args, "-o", str(Path(tmp) / "bench.log")]
            )
        with open_bus(None, interface="rig_hub", channel=hub.channel) as bus:
            tcu = sup.start_rig(
                "rig tcu",
                [
                    "tcu",
                    *bus_args,
                    "--clock",
                    Clock.LOCKSTEP.value,
                    "--seed",
                    "1",
                    "--rt-priority",
                    str(args.rt_priority),
                ],
            )
            exciter = Exciter(bus)
            exciter.wait_for_tcu(30.0)
            scheduling = (
                f"SCHED_FIFO {args.rt_priority}" if args.rt_priority else "normal scheduling"
            )
            print(
                f"profile {profile.name}, {len(profile.t)} steps "
                f"({profile.duration:.0f} s simulated), "
                f"logger {'off' if args.no_logger else 'on'}, {scheduling}, "
                f"load average {os.getloadavg()[0]:.2f}, {os.cpu_count()} CPUs"
            )
            pids = {"tcu": tcu.pid, "hub": hub.pid, "sender": os.getpid()}
            if logger is not None:
                pids["logger"] = logger.pid
            print(
                f"{'window':>6} {'wall s':>8} {'us/step':>8} "
                + " ".join(f"{name + ' cpu':>10}" for name in pids)
                + f" {'speed':>8}  bar {BAR:.0f}x (cpu in us/step)"
            )
            for window in args.window:
                cpu0 = {name: cpu_seconds(pid) for name, pid in pids.items()}
                started = time.perf_counter()
                result = exciter.run(
                    profile, clock=Clock.LOCKSTEP, timeout_s=10.0, window=window, progress=False
                )
                wall = time.perf_counter() - started
                cpu = {name: cpu_seconds(pid) - cpu0[name] for name, pid in pids.items()}
                verdict = "ok" if result.speed >= BAR else "BELOW BAR"
                print(
                    f"{window:>6} {wall:>8.2f} {1e6 * wall / result.steps:>8.0f} "
                    + " ".join(f"{1e6 * c / result.steps:>10.0f}" for c in cpu.values())
                    + f" {result.speed:>7.1f}x  {verdict}",
                    flush=True,
                )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
