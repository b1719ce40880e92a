"""``rig monitor`` under load: its CPU, the frames it drops, and whether it slows the bus.

Writes a log of valid rig traffic (HIL_DutyCmd, TCU_Pressure and OBS_Pressure every
step, TCU_Status and TCU_CmdStats every 10 steps, OBS_Status every 100: 321 frames per
100 steps), starts a private loopback hub, and plays the log with ``rig replay`` at
100 steps/s (realtime) and at 1000 steps/s (about the pace of a lockstep run on this
machine), each time first without and then with ``rig monitor --plain`` listening.
Everything is read from the processes' typed status reports (``rig.status``): the
monitor's frames received and dropped, counter gaps, and CPU time over its listening
time (from ready to SIGTERM, which ends it once the replay is done); the replay's own
timing error. Bar: 0 frames dropped or lost, and the replay's
p99 timing error with the monitor no worse than the machine's noise without it.

    .venv/bin/python benchmarks/monitor_load.py               # 30 s of traffic per run
    .venv/bin/python benchmarks/monitor_load.py --seconds 10
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import can

from rig.bus.hub_process import HubProcess
from rig.codec import Codec
from rig.status import STATUS_FILE_ENV, last_event
from rig.vocab import (
    CMD_STATS,
    COMMAND,
    OBS_STATUS,
    OBSERVED,
    PRESSURE,
    STATUS,
    STATUS_EVERY,
    STEP_S,
)

RIG = (sys.executable, "-m", "rig")
#: (message, period in steps, offset within the step in seconds): the rig's traffic.
TRAFFIC = (
    (COMMAND, 1, 0.0000),
    (PRESSURE, 1, 0.0004),
    (OBSERVED, 1, 0.0009),
    (STATUS, STATUS_EVERY, 0.0006),
    (CMD_STATS, STATUS_EVERY, 0.0007),
    (OBS_STATUS, round(1.0 / STEP_S), 0.0012),
)


def write_log(path: Path, seconds: float) -> int:
    """A candump log of ``seconds`` of valid, E2E-protected rig traffic; returns the frame count."""
    codec = Codec()
    count = 0
    with can.Logger(str(path)) as writer:
        for k in range(round(seconds / STEP_S)):
            values = {
                COMMAND: {"PCSV_Duty": 10 + 10 * (k % 200) / 200, "SOL_Duty": 50.0, "Cmd_Tick": k},
                PRESSURE: {"P_Eff": (k % 300) * 0.01, "P_Line": 8.0, "Step_Tick": k},
                OBSERVED: {"P_Eff_Pred": (k % 300) * 0.01, "P_Eff_Sim": (k % 300) * 0.009},
            }
            for name, period, offset in TRAFFIC:
                if k % period == 0:
                    msg = codec.encode(name, values.get(name, {}))
                    msg.timestamp = 1_700_000_000.0 + k * STEP_S + offset
                    writer(msg)
                    count += 1
    return count


def replay(log: Path, channel: str, speed: float, status: Path) -> dict:
    env = {**os.environ, STATUS_FILE_ENV: str(status)}
    command = [*RIG, "replay", str(log), "-i", "rig_hub", "-c", channel, "--speed", str(speed)]
    proc = subprocess.run(command, env=env, capture_output=True, text=True)
    result = last_event(status, "result")
    if proc.returncode != 0 or result is None:
        raise SystemExit(f"rig replay failed ({proc.returncode}): {proc.stderr.strip()}")
    return result.fields


def run(log: Path, frames: int, channel: str, speed: float, seconds: float, work: Path) -> dict:
    alone = replay(log, channel, speed, work / f"alone-{speed}.status")
    status = work / f"monitor-{speed}.status"
    monitor = subprocess.Popen(
        [*RIG, "monitor", "-i", "rig_hub", "-c", channel, "--plain"],
        env={**os.environ, STATUS_FILE_ENV: str(status)},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 60
    while last_event(status, "ready") is None:
        if monitor.poll() is not None or time.monotonic() > deadline:
            raise SystemExit(f"rig monitor did not start: {monitor.communicate()[1].strip()}")
        time.sleep(0.05)
    watched = replay(log, channel, speed, work / f"watched-{speed}.status")
    time.sleep(1.0)  # the last frames reach the monitor
    monitor.send_signal(signal.SIGTERM)
    _, err = monitor.communicate(timeout=60)
    result = last_event(status, "result")
    if monitor.returncode != 0 or result is None:
        raise SystemExit(f"rig monitor failed ({monitor.returncode}): {err.strip()}")
    fields = result.fields
    messages = fields["messages"].values()
    return {
        "steps_per_s": round(speed / STEP_S),
        "frames_sent": frames,
        "monitor_received": fields["received"],
        "monitor_dropped": fields["dropped"],
        "counter_gaps": sum(m["counter_gaps"] for m in messages),
        "rejects": sum(sum(m["rejects"].values()) for m in messages),
        "monitor_cpu_percent": 100.0 * fields["cpu_s"] / fields["wall_s"],
        "monitor_cpu_ms_per_1000_frames": 1e6 * fields["cpu_s"] / max(fields["received"], 1),
        "replay_p99_us_alone": alone["p99_abs"] * 1e6,
        "replay_p99_us_watched": watched["p99_abs"] * 1e6,
        "replay_max_us_alone": alone["max_abs"] * 1e6,
        "replay_max_us_watched": watched["max_abs"] * 1e6,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--seconds", type=float, default=30.0, help="recorded traffic per run (default 30)"
    )
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="monitor-bench-") as tmp:
        work = Path(tmp)
        log = work / "traffic.log"
        frames = write_log(log, args.seconds)
        print(f"log: {frames} frames, {args.seconds:g} s of rig traffic")
        with HubProcess() as hub:
            results = [
                run(log, frames, hub.channel, speed, args.seconds, work) for speed in (1.0, 10.0)
            ]
    print(
        f"{'steps/s':>7} {'received':>15} {'dropped':>7} {'gaps':>5} {'CPU %':>6} "
        f"{'ms/1k fr':>8} {'replay p99 us alone/watched':>28} {'max us alone/watched':>21}"
    )
    for r in results:
        print(
            f"{r['steps_per_s']:>7} {r['monitor_received']:>7}/{r['frames_sent']:<7} "
            f"{r['monitor_dropped']:>7} {r['counter_gaps']:>5} {r['monitor_cpu_percent']:>6.1f} "
            f"{r['monitor_cpu_ms_per_1000_frames']:>8.1f} "
            f"{r['replay_p99_us_alone']:>13.0f} / {r['replay_p99_us_watched']:<12.0f} "
            f"{r['replay_max_us_alone']:>9.0f} / {r['replay_max_us_watched']:<9.0f}"
        )
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
