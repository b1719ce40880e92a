"""Replay timing: ``rig replay`` next to python-can's ``can.player`` on the same log.

Writes a candump log of typical rig traffic at 1x (HIL_DutyCmd, TCU_Pressure and
OBS_Pressure every 10 ms, TCU_Status and TCU_CmdStats every 100 ms, OBS_Status
every second: 321 frames/s), starts a private loopback hub, and replays the log
with each tool in turn while a receiver on the hub records the hub's arrival
stamp of every frame. The timing error of frame i is its lag
``arrival_i - ts_i`` minus the median lag (one constant offset is when playback
started, not a timing error); drift is the least-squares slope of that error
over the run, given only over a span of ``MIN_DRIFT_SPAN_S`` (10 s) or more.
Bar: p99 at most 1 ms, no drift.

    .venv/bin/python benchmarks/replay_timing.py            # 10 minutes of log per tool
    .venv/bin/python benchmarks/replay_timing.py --minutes 1
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import can
import numpy as np

from rig.bus.hub_process import HubProcess
from rig.codec import Codec
from rig.replay.timing import MIN_DRIFT_SPAN_S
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

ROOT = Path(__file__).resolve().parent.parent
PYTHON = sys.executable
#: (message, period in steps, offset within the step in seconds): the rig's traffic.
TRAFFIC = (
    (COMMAND, 1, 0.0000),
    (PRESSURE, 1, 0.0004),
    (OBSERVED, 1, 0.0009),
    (STATUS, STATUS_EVERY, 0.0006),
    (CMD_STATS, STATUS_EVERY, 0.0007),
    (OBS_STATUS, round(1.0 / STEP_S), 0.0012),
)


def write_log(path: Path, minutes: float) -> int:
    """A candump log of ``minutes`` of rig traffic; returns the frame count."""
    steps = round(minutes * 60 / STEP_S)
    rng = np.random.default_rng(0)
    codec = Codec()
    traffic = [(codec.frame_id(name), period, offset) for name, period, offset in TRAFFIC]
    count = 0
    with can.Logger(str(path)) as writer:
        for k in range(steps):
            for arbitration_id, period, offset in traffic:
                if k % period == 0:
                    data = rng.integers(0, 256, 8, dtype=np.uint8).tobytes()
                    writer(
                        can.Message(
                            arbitration_id=arbitration_id,
                            is_extended_id=False,
                            data=data,
                            timestamp=1_700_000_000.0 + k * STEP_S + offset,
                            channel="vcan0",
                        )
                    )
                    count += 1
    return count


class Receiver(threading.Thread):
    """Records the hub's arrival stamp of every frame until ``expected`` arrived or stopped."""

    def __init__(self, channel: str, expected: int) -> None:
        super().__init__(daemon=True)
        self.bus = can.Bus(interface="rig_hub", channel=channel)
        self.expected = expected
        self.stamps: list[float] = []
        self.done = threading.Event()

    def run(self) -> None:
        while len(self.stamps) < self.expected and not self.done.is_set():
            msg = self.bus.recv(timeout=0.2)
            if msg is not None:
                self.stamps.append(msg.timestamp)
        self.done.set()


def measure(
    name: str, command: list[str], channel: str, log_stamps: np.ndarray, timeout: float
) -> dict:
    receiver = Receiver(channel, len(log_stamps))
    receiver.start()
    time.sleep(0.3)  # the receiver is registered at the hub before the first frame
    started = time.perf_counter()
    proc = subprocess.run(command, capture_output=True, text=True, timeout=timeout)
    wall = time.perf_counter() - started
    receiver.done.wait(5.0)
    receiver.done.set()
    receiver.join()
    receiver.bus.shutdown()
    if proc.returncode != 0:
        raise SystemExit(f"{name} failed ({proc.returncode}): {proc.stderr.strip()}")
    got = np.asarray(receiver.stamps)
    n = min(len(got), len(log_stamps))
    # Error against the schedule, up to one constant offset (when playback started):
    # the median of arrival minus recorded time is the reference.
    lag = got[:n] - log_stamps[:n]
    error = lag - np.median(lag)
    t = log_stamps[:n] - log_stamps[0]
    abs_error = np.abs(error)
    result = {
        "tool": name,
        "frames_sent": len(log_stamps),
        "frames_received": len(got),
        "p50_abs_us": float(np.percentile(abs_error, 50) * 1e6),
        "p99_abs_us": float(np.percentile(abs_error, 99) * 1e6),
        "max_abs_us": float(abs_error.max() * 1e6),
        "mean_us": float(error.mean() * 1e6),
        # A slope over a short span is jitter, not drift (as in rig replay's own report).
        "drift_us_per_min": (
            float(np.polyfit(t, error, 1)[0] * 60e6) if t[-1] >= MIN_DRIFT_SPAN_S else None
        ),
        "wall_s": wall,
    }
    own = re.search(r"replayed .*", proc.stderr)
    if own:
        result["self_report"] = own.group(0)
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--minutes", type=float, default=10.0, help="length of the log (default 10)"
    )
    parser.add_argument("--json", type=Path, help="also write the results here")
    parser.add_argument(
        "--chrt",
        action="store_true",
        help=(
            "run both tools and the hub under `chrt -f 10` (SCHED_FIFO): takes a busy machine "
            "out of the measurement"
        ),
    )
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="replay-bench-") as tmp:
        workdir = Path(tmp)
        log_path = workdir / "traffic.log"
        frames = write_log(log_path, args.minutes)
        stamps = np.array([m.timestamp for m in can.LogReader(str(log_path))])
        print(
            ("under chrt -f 10; " if args.chrt else "")
            + f"log: {frames} frames, {args.minutes:g} min of rig traffic "
            f"({frames / (args.minutes * 60):.0f} frames/s)"
        )
        timeout = args.minutes * 60 * 1.5 + 60
        prefix = ["chrt", "-f", "10"] if args.chrt else []
        with HubProcess() as hub:
            channel = hub.channel
            if args.chrt:  # the hub stamps the arrivals: it must not wait for a CPU either
                subprocess.run(["chrt", "-f", "-p", "10", str(hub.pid)], check=True)
            results = [
                measure(
                    "rig replay",
                    [
                        *prefix,
                        PYTHON,
                        "-m",
                        "rig",
                        "replay",
                        str(log_path),
                        "-i",
                        "rig_hub",
                        "-c",
                        channel,
                    ],
                    channel,
                    stamps,
                    timeout,
                ),
                measure(
                    "can.player",
                    [
                        *prefix,
                        PYTHON,
                        "-m",
                        "can.player",
                        "-i",
                        "rig_hub",
                        "-c",
                        channel,
                        str(log_path),
                    ],
                    channel,
                    stamps,
                    timeout,
                ),
            ]
    print(
        f"{'tool':<12} {'frames':>15} {'p50 us':>8} {'p99 us':>8} {'max us':>8} {'mean us':>8} "
        f"{'drift us/min':>13}"
    )
    for r in results:
        drift = "n/a" if r["drift_us_per_min"] is None else f"{r['drift_us_per_min']:+.2f}"
        print(
            f"{r['tool']:<12} {r['frames_received']:>7}/{r['frames_sent']:<7} "
            f"{r['p50_abs_us']:>8.0f} {r['p99_abs_us']:>8.0f} {r['max_abs_us']:>8.0f} "
            f"{r['mean_us']:>+8.0f} {drift:>13}"
        )
    for r in results:
        if "self_report" in r:
            print(f"{r['tool']} self-report: {r['self_report']}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
