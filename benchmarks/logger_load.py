"""Logger under load: a saturated 1 Mbit/s bus (8,000 frames/s) through the loopback hub.

A sender process sends numbered frames at ``--rate`` for ``--seconds``; ``rig log``
and python-can's ``python -m can.logger`` record the same run side by side. Prints
frames sent, recorded and lost by each, out-of-order frames, and CPU share of one core.

    .venv/bin/python benchmarks/logger_load.py --seconds 60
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

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from rig.bus.service import hub_stats  # noqa: E402
from rig.logio import read_frames  # noqa: E402

SENDER = r"""
import struct, sys, time
import can
bus = can.Bus(interface="rig_hub", channel=sys.argv[1])
rate, seconds = float(sys.argv[2]), float(sys.argv[3])
total = int(rate * seconds)
ids = [0x400 + k for k in range(16)]  # outside the CAN matrix: numbered frames
pack = struct.Struct("<IHH").pack
start = time.perf_counter()
sent = 0
while sent < total:
    due = min(total, int((time.perf_counter() - start) * rate) + 1)
    while sent < due:
        data = pack(sent, 0xA5A5, 0x5A5A)
        bus.send(can.Message(arbitration_id=ids[sent % 16], is_extended_id=False, data=data))
        sent += 1
    time.sleep(0.0005)
elapsed = time.perf_counter() - start
bus.shutdown()
print(f"{sent} {elapsed:.3f}")
"""


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def check(path: Path, sent: int) -> tuple[int, int, int]:
    """(frames recorded, frames lost, frames out of order) of one log."""
    seen = set()
    out_of_order = 0
    last = -1
    for msg in read_frames(path):
        seq = int.from_bytes(msg.data[:4], "little")
        seen.add(seq)
        if seq < last:
            out_of_order += 1
        last = seq
    return len(seen), sent - len(seen & set(range(sent))), out_of_order


def wait_for_clients(channel: str, count: int, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while hub_stats(channel)["clients"] < count:
        if time.monotonic() > deadline:
            raise SystemExit(f"loggers did not connect within {timeout} s")
        time.sleep(0.05)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument(
        "--rate", type=float, default=8000.0, help="frames per second (default 8000)"
    )
    parser.add_argument(
        "--suffix", default=".log", help="log format of both loggers (default .log)"
    )
    args = parser.parse_args()
    python = sys.executable
    with tempfile.TemporaryDirectory(prefix="logger_load-") as tmp:
        tmpdir = Path(tmp)
        ready = tmpdir / "hub.ready"
        hub = subprocess.Popen(
            [python, "-m", "rig", "bus", "serve", "--port", "0", "--ready-file", str(ready)],
            stderr=subprocess.DEVNULL,
        )
        processes = [hub]
        try:
            while not ready.exists():
                time.sleep(0.02)
            info = json.loads(ready.read_text())
            channel = f"{info['host']}:{info['port']}"
            bus_flags = ["-i", "rig_hub", "-c", channel]
            rig_log_path = tmpdir / f"rig{args.suffix}"
            can_log_path = tmpdir / f"canlogger{args.suffix}"
            rig_log = subprocess.Popen(
                [python, "-m", "rig", "log", "-o", str(rig_log_path), *bus_flags],
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
            can_logger = subprocess.Popen(
                [python, "-m", "can.logger", *bus_flags, "-f", str(can_log_path)],
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
            processes += [rig_log, can_logger]
            wait_for_clients(channel, 2)
            cpu_before = {p.pid: cpu_seconds(p.pid) for p in (hub, rig_log, can_logger)}
            wall_start = time.monotonic()
            sender = subprocess.run(
                [python, "-c", SENDER, channel, str(args.rate), str(args.seconds)],
                capture_output=True,
                text=True,
                check=True,
            )
            time.sleep(1.0)  # let the last frames reach the loggers
            wall = time.monotonic() - wall_start
            cpu = {
                p.pid: (cpu_seconds(p.pid) - cpu_before[p.pid]) / wall
                for p in (hub, rig_log, can_logger)
            }
            relayed = hub_stats(channel)["frames_relayed"]
            for process in (rig_log, can_logger):
                process.send_signal(signal.SIGINT)
            rig_out, _ = rig_log.communicate(timeout=60)
            can_logger.communicate(timeout=60)
            sent, send_seconds = sender.stdout.split()
            sent_frames = int(sent)
            print(
                f"sender: {sent_frames} frames in {float(send_seconds):.2f} s "
                f"({sent_frames / float(send_seconds):.0f} frames/s); hub relayed {relayed}"
            )
            print(
                f"{'logger':<22}{'recorded':>10}{'lost':>8}{'out of order':>14}"
                f"{'CPU % of a core':>17}{'exit':>6}"
            )
            for name, process, path in (
                ("rig log", rig_log, rig_log_path),
                ("python -m can.logger", can_logger, can_log_path),
            ):
                recorded, lost, disorder = check(path, sent_frames)
                print(
                    f"{name:<22}{recorded:>10}{lost:>8}{disorder:>14}"
                    f"{100 * cpu[process.pid]:>17.1f}"
                    f"{process.returncode:>6}"
                )
            print(f"{'loopback hub':<22}{'':>10}{'':>8}{'':>14}{100 * cpu[hub.pid]:>17.1f}")
            print(rig_out.strip())
        finally:
            for process in processes:
                if process.poll() is None:
                    process.kill()
                    process.wait()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
