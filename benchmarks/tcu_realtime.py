"""Realtime TCU: p99 step jitter and CPU share of one core (bar: p99 <= 1 ms, CPU <= 25 %).

Starts a private loopback hub and ``rig tcu --clock realtime`` as a separate
process, sends a realtime profile to it from this process (one HIL_DutyCmd per
10 ms on a drift-free schedule), then stops the TCU and reports the jitter
summary it prints at exit (lateness of each step start against its absolute
deadline) and the CPU time it used during the run (from /proc, without its
start-up), next to the machine's load average.

    .venv/bin/python benchmarks/tcu_realtime.py --duration 60 [--rt-priority 50]
"""

from __future__ import annotations

import argparse
import os
import re
import time

from rig.bus import open_bus
from rig.bus.hub_process import HubProcess
from rig.campaign import Supervisor
from rig.excite import Exciter
from rig.profiles import build_profile
from rig.vocab import Clock

BAR_P99_MS = 1.0
BAR_CPU = 0.25


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process, from /proc/PID/stat."""
    with open(f"/proc/{pid}/stat") as stat:
        fields = stat.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--duration", type=float, default=60.0, help="seconds of realtime experiment (default: 60)"
    )
    parser.add_argument(
        "--profile", default="multisine", help="profile or preset to send (default: multisine)"
    )
    parser.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        metavar="N",
        help="pass --rt-priority N to rig tcu (SCHED_FIFO; default: normal scheduling)",
    )
    args = parser.parse_args()
    profile = build_profile(args.profile, duration=args.duration)
    os.environ.pop("CAN_INTERFACE", None)
    with HubProcess() as hub, Supervisor() as sup:
        bus_args = ["-i", "rig_hub", "-c", hub.channel]
        with open_bus(None, interface="rig_hub", channel=hub.channel) as bus:
            tcu = sup.start_rig(
                "rig tcu",
                [
                    "tcu",
                    *bus_args,
                    "--clock",
                    Clock.REALTIME.value,
                    "--seed",
                    "1",
                    "--rt-priority",
                    str(args.rt_priority),
                ],
            )
            exciter = Exciter(bus)
            exciter.wait_for_tcu(30.0)
            load_before = os.getloadavg()[0]
            cpu0, wall0 = cpu_seconds(tcu.pid), time.monotonic()
            result = exciter.run(profile, clock=Clock.REALTIME, progress=False)
            cpu1, wall1 = cpu_seconds(tcu.pid), time.monotonic()
        code = sup.stop(tcu)
    summary = "\n".join(tcu.output())
    match = re.search(
        r"p50 ([\d.]+) ms, p99 ([\d.]+) ms, max ([\d.]+) ms over (\d+) steps, (\d+) overruns",
        summary,
    )
    if code != 0 or match is None:
        print(f"rig tcu exited with {code}:\n{summary}")
        return 1
    p50, p99, worst = (float(match[i]) for i in (1, 2, 3))
    steps, overruns = int(match[4]), int(match[5])
    cpu = (cpu1 - cpu0) / (wall1 - wall0)
    scheduling = f"SCHED_FIFO {args.rt_priority}" if args.rt_priority else "normal scheduling"
    print(
        f"rig tcu with {scheduling}; profile {profile.name}, "
        f"{result.steps} commands sent in {result.wall_s:.1f} s, "
        f"{result.answers} TCU_Pressure frames seen; load average {load_before:.2f} -> "
        f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs"
    )
    print(f"sender: {result.send_jitter}")
    print(f"{'metric':<22} {'measured':>10} {'bar':>8}")
    print(f"{'step jitter p50 (ms)':<22} {p50:>10.3f} {'':>8}")
    print(
        f"{'step jitter p99 (ms)':<22} {p99:>10.3f} {BAR_P99_MS:>8.2f}  "
        f"{'ok' if p99 <= BAR_P99_MS else 'ABOVE BAR'}"
    )
    print(f"{'step jitter max (ms)':<22} {worst:>10.3f} {'':>8}")
    print(f"{'steps / overruns':<22} {steps:>5} / {overruns:<4}")
    print(
        f"{'CPU share of one core':<22} {100 * cpu:>9.1f}% {100 * BAR_CPU:>7.0f}%  "
        f"{'ok' if cpu <= BAR_CPU else 'ABOVE BAR'}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
