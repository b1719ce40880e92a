"""Observer latency and throughput: ``rig observe`` live on the loopback hub, and offline.

1. Per-step cost in-process: the bare network arithmetic (the observer's
   predictor, compiled for NARX parts: push, one-step and free-run), the full
   observer step (decode and E2E-check two frames, pair, step), and that plus
   encoding ``OBS_Pressure``.
2. Offline: :func:`rig.observer.observe_frames` over frames in memory, and
   ``observe_log`` over a candump file (including parsing), in frames per second.
3. Live: a ``rig observe`` process on a private hub, fed a lockstep-announced TCU
   stream at 100 Hz (``HIL_DutyCmd`` + ``TCU_Pressure`` every 10 ms), first alone,
   then buried in filler traffic of other ids at increasing total frame rates
   (8,000 frames/s is a saturated 1 Mbit/s bus). For each level: the daemon's own
   latency (``recv`` return to ``send`` return, from ``OBS_Status``), the hub-stamped
   end-to-end latency, and drops (a ``TCU_Pressure`` without its ``OBS_Pressure``).

The model is ``--models DIR`` if given (default: the shipped ``models/`` if it holds
one), else a paper-sized combined NARX (MPC 10/9 delays, APC 9/8, 8 hidden units,
random weights: the same arithmetic as a trained one).

    .venv/bin/python benchmarks/observer_latency.py
    .venv/bin/python benchmarks/observer_latency.py --seconds 5 --rates 0 8000
"""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import can
import numpy as np

import rig
from rig.bus.hub_process import HubProcess
from rig.codec import Codec
from rig.errors import ModelFileError
from rig.ident import CombinedModel, DelayStructure, NarxModel, Normalisation, save_model
from rig.observer import Observer, load_observer_model, observe_frames, observe_log
from rig.observer.kernel import compiled_predictor
from rig.replay import wait_until
from rig.vocab import STEP_S

FILLER_IDS = tuple(range(0x600, 0x610))  # not in the CAN matrix: the observer drops them unread


def paper_sized_model() -> CombinedModel:
    rng = np.random.default_rng(0)

    def part(na: int, nb: int, y_mean: float) -> NarxModel:
        s = DelayStructure(na, nb, 1, 1)
        return NarxModel(
            s,
            Normalisation(np.array([50.0]), np.array([20.0]), y_mean, 2.0),
            STEP_S,
            rng.normal(0, 0.2, (8, s.d)),
            rng.normal(0, 0.1, 8),
            rng.normal(0, 0.3, 8),
            0.0,
        )

    return CombinedModel(part(10, 9, 7.0), part(9, 8, 3.0))


def pick_model(models: Path | None) -> tuple[CombinedModel, str]:
    try:
        return load_observer_model(models or rig.MODELS_DIR), str(models or rig.MODELS_DIR)
    except ModelFileError:
        if models is not None:
            raise
        return paper_sized_model(), "paper-sized combined NARX (random weights)"


def inputs(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    k = np.arange(n)
    pcsv = np.round(np.clip(20 + 8 * np.sin(k / 37) + rng.normal(0, 1, n), 10, 30), 2)
    sol = np.round(np.clip(60 + 35 * np.sin(k / 23), 0, 100), 2)
    y = np.round(3 + 2.5 * np.sin(k / 29) + rng.normal(0, 0.05, n), 3)
    return pcsv, sol, y


def stream(codec: Codec, n: int) -> list[can.Message]:
    pcsv, sol, y = inputs(n)
    out = [codec.encode("TCU_Status", {"Clock_Mode": 1})]
    for k in range(n):
        out.append(
            codec.encode(
                "HIL_DutyCmd", {"PCSV_Duty": pcsv[k], "SOL_Duty": sol[k], "Cmd_Tick": k % 65536}
            )
        )
        out.append(
            codec.encode("TCU_Pressure", {"P_Eff": y[k], "P_Line": 6.0, "Step_Tick": k % 65536})
        )
    for i, msg in enumerate(out):
        msg.timestamp = i * STEP_S / 2
    return out


def per_step_costs(model: CombinedModel, steps: int = 5000) -> dict[str, float]:
    codec = Codec()
    pcsv, sol, y = inputs(steps)
    predictor = compiled_predictor(model) or model.predictor()  # what the observer runs
    for k in range(50):  # fill the delay lines first
        predictor.push((pcsv[k], sol[k]), y[k])
    t = time.perf_counter()
    for k in range(steps):
        predictor.push((pcsv[k], sol[k]), y[k])
        predictor.predict_next()
        predictor.simulate_next()
    arithmetic = (time.perf_counter() - t) / steps
    frames = stream(codec, steps)
    observer = Observer(model, codec)
    t = time.perf_counter()
    for msg in frames:
        observer.feed(msg)
    observe = (time.perf_counter() - t) / steps
    observer = Observer(model, codec)
    encode = codec.encode
    t = time.perf_counter()
    for msg in frames:
        estimate = observer.feed(msg)
        if estimate is not None:
            encode("OBS_Pressure", estimate.signals())
    full = (time.perf_counter() - t) / steps
    return {"arithmetic": arithmetic, "observer_step": observe, "observer_step_and_encode": full}


def offline_rates(model: CombinedModel, workdir: Path, steps: int = 20000) -> dict[str, float]:
    frames = stream(Codec(), steps)
    run = observe_frames(frames, model)
    path = workdir / "offline.log"
    with can.Logger(str(path)) as writer:
        for msg in frames:
            writer(msg)
    t = time.perf_counter()
    from_file = observe_log(path, model)
    seconds = time.perf_counter() - t
    return {"in_memory": run.frames_per_second, "from_log": from_file.frames / seconds}


class Monitor(threading.Thread):
    """Receives TCU_Pressure, OBS_Pressure and OBS_Status with the hub's stamps."""

    def __init__(self, channel: str, codec: Codec) -> None:
        super().__init__(daemon=True)
        self.codec = codec
        self.ids = {codec.frame_id(n): n for n in ("TCU_Pressure", "OBS_Pressure", "OBS_Status")}
        self.bus = can.Bus(
            interface="rig_hub",
            channel=channel,
            can_filters=[{"can_id": i, "can_mask": 0x7FF} for i in self.ids],
        )
        self.seen: dict[str, list[tuple[float, can.Message]]] = {n: [] for n in self.ids.values()}
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            msg = self.bus.recv(timeout=0.1)
            if msg is not None and msg.arbitration_id in self.ids:
                self.seen[self.ids[msg.arbitration_id]].append((msg.timestamp, msg))

    def mark(self) -> dict[str, int]:
        return {n: len(v) for n, v in self.seen.items()}


def feed(
    channel: str, codec: Codec, seconds: float, rate: int, start_tick: int
) -> tuple[int, float]:
    """Send 100 Hz TCU steps plus filler so the total is ``rate`` frames/s.

    Returns (steps, achieved rate)."""
    bus = can.Bus(interface="rig_hub", channel=channel)
    steps = int(seconds / STEP_S)
    pcsv, sol, y = inputs(steps, seed=start_tick)
    filler_per_step = max(0, round(rate * STEP_S) - 2)
    filler = [
        can.Message(
            arbitration_id=FILLER_IDS[i % len(FILLER_IDS)], data=bytes(8), is_extended_id=False
        )
        for i in range(filler_per_step)
    ]
    sent = 0
    chunks = 10  # filler spread over 1 ms slots
    t0 = time.perf_counter() + 0.01
    try:
        for k in range(steps):
            tick = (start_tick + k) % 65536
            base = t0 + k * STEP_S
            wait_until(base)
            bus.send(
                codec.encode(
                    "HIL_DutyCmd", {"PCSV_Duty": pcsv[k], "SOL_Duty": sol[k], "Cmd_Tick": tick}
                )
            )
            bus.send(
                codec.encode("TCU_Pressure", {"P_Eff": y[k], "P_Line": 6.0, "Step_Tick": tick})
            )
            sent += 2
            for c in range(chunks):
                part = filler[c * len(filler) // chunks : (c + 1) * len(filler) // chunks]
                if part:
                    wait_until(base + c * STEP_S / chunks)
                    for msg in part:
                        bus.send(msg)
                    sent += len(part)
        elapsed = time.perf_counter() - t0
        # Close only after the hub has read everything: HubBus.shutdown() with unread
        # incoming frames resets the connection, which can drop the last frames sent.
        time.sleep(0.5)
    finally:
        bus.shutdown()
    return steps, sent / elapsed


def live_levels(model_dir: Path, rates: list[int], seconds: float, prefix: list[str]) -> list[dict]:
    codec = Codec()
    results = []
    with HubProcess() as hub:
        if prefix:
            subprocess.run(["chrt", "-f", "-p", "10", str(hub.pid)], check=True)
        with tempfile.TemporaryFile() as err:
            daemon = subprocess.Popen(
                [
                    *prefix,
                    sys.executable,
                    "-m",
                    "rig",
                    "observe",
                    "-i",
                    "rig_hub",
                    "-c",
                    hub.channel,
                    "--models",
                    str(model_dir),
                ],
                stdout=subprocess.DEVNULL,
                stderr=err,
            )
            monitor = Monitor(hub.channel, codec)
            monitor.start()
            try:
                announce = can.Bus(interface="rig_hub", channel=hub.channel)
                deadline = time.monotonic() + 120
                while not monitor.seen["OBS_Status"]:  # the daemon is up and on the hub
                    if time.monotonic() > deadline or daemon.poll() is not None:
                        raise SystemExit("rig observe did not start")
                    time.sleep(0.2)
                announce.send(codec.encode("TCU_Status", {"Clock_Mode": 1}))
                announce.shutdown()
                tick = 0
                for rate in rates:
                    before = monitor.mark()
                    steps, achieved = feed(hub.channel, codec, seconds, rate, tick)
                    tick += steps + 10  # a gap between levels: re-initialises, counted as such
                    time.sleep(1.5)  # answers in flight, and one more OBS_Status
                    results.append(level_result(monitor, codec, before, steps, rate, achieved))
            finally:
                monitor.stop.set()
                monitor.join()
                monitor.bus.shutdown()
                daemon.send_signal(signal.SIGTERM)
                daemon.wait(15)
            err.seek(0)
            summary = [
                line
                for line in err.read().decode(errors="replace").splitlines()
                if "stopped:" in line
            ]
    if summary:
        print("daemon:", summary[-1])
    return results


def level_result(
    monitor: Monitor, codec: Codec, before: dict, steps: int, rate: int, achieved: float
) -> dict:
    pressures = monitor.seen["TCU_Pressure"][before["TCU_Pressure"] :]
    answers = monitor.seen["OBS_Pressure"][before["OBS_Pressure"] :]
    statuses = monitor.seen["OBS_Status"][before["OBS_Status"] :]
    status = codec.decode(statuses[-1][1]).signals if statuses else {}
    n = min(len(pressures), len(answers))
    e2e = np.array([answers[i][0] - pressures[i][0] for i in range(n)]) * 1e6
    return {
        "rate": rate,
        "achieved": achieved,
        "steps": steps,
        "pressures_seen": len(pressures),
        "answers": len(answers),
        "drops": steps - len(answers),
        "daemon_p50_us": status.get("Latency_P50", float("nan")) * 1e3,
        "daemon_p99_us": status.get("Latency_P99", float("nan")) * 1e3,
        "e2e_p50_us": float(np.percentile(e2e, 50)) if n else float("nan"),
        "e2e_p99_us": float(np.percentile(e2e, 99)) if n else float("nan"),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--models", type=Path, help="models directory (default: shipped models/, else paper-sized)"
    )
    parser.add_argument(
        "--seconds", type=float, default=12.0, help="seconds per live level (default 12)"
    )
    parser.add_argument(
        "--rates",
        type=int,
        nargs="+",
        default=[0, 8000, 12000, 16000],
        help="total frame rates of the live levels (0: the 100 Hz TCU stream alone)",
    )
    parser.add_argument(
        "--chrt",
        action="store_true",
        help="run the daemon and the hub under `chrt -f 10` (SCHED_FIFO)",
    )
    args = parser.parse_args()
    model, source = pick_model(args.models)
    print(f"model: {source}")
    costs = per_step_costs(model)
    print(
        "per-step cost in-process (us): network arithmetic {:.1f}, observer step {:.1f}, "
        "observer step + OBS_Pressure encode {:.1f}".format(*(v * 1e6 for v in costs.values()))
    )
    with tempfile.TemporaryDirectory(prefix="observer-bench-") as tmp:
        workdir = Path(tmp)
        rates = offline_rates(model, workdir)
        print(
            f"offline: {rates['in_memory']:.0f} frames/s in memory, "
            f"{rates['from_log']:.0f} frames/s from a .log file"
        )
        model_dir = args.models
        if model_dir is None or not model_dir.exists():
            model_dir = workdir / "models"
            save_model(model, model_dir / "combined.npz")
        levels = live_levels(
            model_dir, args.rates, args.seconds, ["chrt", "-f", "10"] if args.chrt else []
        )
    print(
        f"{'offered fps':>11} {'achieved':>9} {'steps':>6} {'answered':>8} {'drops':>6} "
        f"{'daemon p50/p99 us':>18} {'end-to-end p50/p99 us':>22}"
    )
    for r in levels:
        print(
            f"{r['rate']:>11} {r['achieved']:>9.0f} {r['steps']:>6} {r['answers']:>8} "
            f"{r['drops']:>6} {r['daemon_p50_us']:>8.0f} / {r['daemon_p99_us']:<7.0f} "
            f"{r['e2e_p50_us']:>10.0f} / {r['e2e_p99_us']:<9.0f}"
        )
    sustained = [r["achieved"] for r in levels if r["drops"] == 0]
    print(
        f"highest total frame rate with zero drops: {max(sustained):.0f} frames/s"
        if sustained
        else "drops at every level"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
