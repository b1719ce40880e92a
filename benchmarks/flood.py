"""A flood of random frames at every rig daemon at once, over the loopback hub.

``rig log``, ``rig observe`` and ``rig tcu --clock lockstep`` run as processes on a
private hub; this process sends ``--frames`` random frames as fast as the hub takes
them: random 11- and 29-bit ids, every id of the CAN matrix with random payloads
and DLCs, remote and error frames, bad CRCs, valid commands with random E2E
counters and out-of-range duties. Then it checks that every daemon still answers
valid traffic and reads what each counted (``TCU_CmdStats``, ``OBS_Status``, the
exit summaries, the log), and prints the flood rate and the time each daemon took
to work through it.

    .venv/bin/python benchmarks/flood.py --frames 100000

``--fairness`` measures instead what a flood does to the latency of legitimate
frames: a flooder sending as fast as the hub takes, ``--stalled`` clients that joined
and never read, and a prober sending one frame every 10 ms (a TCU command's rate)
and timing its echo, which reaches it behind the flood. It runs twice side by side:
with the hub's per-client bounds off (``--max-rate 1e12 --burst 1000000000``, the
relay as it was) and with its defaults.

    .venv/bin/python benchmarks/flood.py --fairness --seconds 5 --stalled 50

``tests/test_reliability_flood.py`` runs :func:`run_flood` and asserts on its result;
``tests/test_bus_relay.py`` checks the fairness mechanism itself.
"""

from __future__ import annotations

import argparse
import json
import math
import random
import re
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import can  # noqa: E402
import numpy as np  # noqa: E402
from cantools.autosar import compute_profile2_crc  # noqa: E402

from rig.bus import HubBus  # noqa: E402
from rig.bus.hub_process import HubProcess  # noqa: E402
from rig.bus.protocol import CTRL_HELLO, control_record  # noqa: E402
from rig.bus.service import hub_stats  # noqa: E402
from rig.campaign import Supervisor  # noqa: E402
from rig.codec import Codec  # noqa: E402
from rig.ident import CombinedModel, DelayStructure, NarxModel, Normalisation, save_model  # noqa: E402
from rig.logio import read_frames  # noqa: E402
from rig.tcu import TcuConfig, TcuCore  # noqa: E402
from rig.vocab import Clock  # noqa: E402

COMMAND, PRESSURE, STATUS, CMD_STATS = "HIL_DutyCmd", "TCU_Pressure", "TCU_Status", "TCU_CmdStats"
#: Flood commands carry ticks below this; the probes after the flood use ticks from here on.
PROBE_TICK = 60_000
#: CmdStats fields and their bit widths (the counts wrap on the bus).
CMD_STATS_BITS = {"Cmd_Accepted": 20, "Rej_CRC": 8, "Rej_Counter": 8, "Rej_DLC": 8, "Rej_Range": 8}


def paper_order_model(seed: int = 0) -> CombinedModel:
    """A combined NARX model with the paper's delay orders (MPC 10/9, APC 9/8), random weights.

    Validity and gap handling depend only on the delay lines, so a random model serves
    every reliability check; its predictions mean nothing.
    """
    rng = np.random.default_rng(seed)

    def part(na: int, nb: int, u_mean: float, y_mean: float) -> NarxModel:
        structure = DelayStructure(na, nb, 1, 1)
        norm = Normalisation(np.array([u_mean]), np.array([20.0]), y_mean, 2.0)
        hidden = 4
        return NarxModel(
            structure,
            norm,
            0.01,
            rng.normal(0, 0.3, (hidden, structure.d)),
            rng.normal(0, 0.1, hidden),
            rng.normal(0, 0.5, hidden),
            0.0,
        )

    return CombinedModel(part(10, 9, 20.0, 7.0), part(9, 8, 50.0, 3.0))


def write_models(directory: Path, seed: int = 0) -> Path:
    """``directory/combined.npz`` of :func:`paper_order_model`; returns ``directory``."""
    save_model(paper_order_model(seed), directory / "combined.npz")
    return directory


# -- the flood -------------------------------------------------------------------------


@dataclass
class FloodPlan:
    """The frames of a flood and what each daemon must make of them.

    ``tcu`` is the change of ``TCU_CmdStats`` the flood causes; ``observer`` the
    rejects by reason the observer must count (``counter`` is an upper bound: the
    observer re-synchronises its counter check after 50 ms without a valid
    command, on the hub's timestamps); ``last_counter`` is the E2E counter the
    TCU last saw on ``HIL_DutyCmd``.
    """

    frames: list[can.Message]
    kinds: Counter
    tcu: dict[str, int]
    observer: dict[str, int]
    answers: int
    last_counter: int | None
    last_tick: int | None


class _CounterModel:
    """The E2E profile 2 receiver rule: delta 1 ok, 0 repeated, else skipped (the new reference)."""

    def __init__(self, last: int | None) -> None:
        self.last = last

    def check(self, counter: int) -> str:
        last, self.last = self.last, counter
        if last is None:
            return "ok"
        delta = (counter - last) % 16
        return "ok" if delta == 1 else "repeated" if delta == 0 else "skipped"


class _NoPlant:
    """The plant of the TCU model: the expected counts need no pressures."""

    def step(self, pcsv: float, sol: float) -> tuple[float, float]:
        return 0.0, 0.0


def build_flood(
    n: int,
    seed: int,
    codec: Codec,
    last_counter: int | None = None,
    last_tick: int | None = None,
) -> FloodPlan:
    """``n`` random frames; the expected counts follow from how each one was made.

    Which valid commands the TCU applies (counter and tick rules) is decided by
    :class:`rig.tcu.TcuCore` itself, fed the same commands after the last probe.
    """
    rng = random.Random(seed)
    matrix = {name: codec.frame_id(name) for name in codec.message_names}
    command_id = matrix[COMMAND]
    observer_ids = {matrix[COMMAND], matrix[PRESSURE], matrix[STATUS]}
    foreign_ids = [i for i in range(0x800) if i not in matrix.values()]
    counters = _CounterModel(last_counter)
    tcu_model = TcuCore(_NoPlant(), TcuConfig(clock=Clock.LOCKSTEP, timeout_s=math.inf), codec)
    if last_counter is not None and last_tick is not None:
        tcu_model.receive(
            codec.encode(
                COMMAND,
                {"PCSV_Duty": 20.0, "SOL_Duty": 50.0, "Cmd_Tick": last_tick},
                counter=last_counter,
            ),
            0.0,
        )
    applied = tcu_model.last_command
    tcu = dict.fromkeys(CMD_STATS_BITS, 0)
    observer = {"crc": 0, "dlc": 0, "range": 0, "counter": 0}
    kinds: Counter = Counter()
    frames: list[can.Message] = []
    answers = 0
    last_applied_counter = last_counter

    def payload(size: int) -> bytes:
        return rng.randbytes(size)

    for _ in range(n):
        roll = rng.random()
        if roll < 0.25:  # a foreign node: any id, any DLC
            kind = "foreign"
            dlc = rng.randint(0, 8)
            frames.append(
                can.Message(
                    arbitration_id=rng.choice(foreign_ids), data=payload(dlc), is_extended_id=False
                )
            )
        elif roll < 0.30:
            kind = "extended"  # 29-bit ids, some equal to a matrix id: not the matrix's frames
            dlc = rng.randint(0, 8)
            frame_id = rng.choice([*matrix.values(), rng.getrandbits(29)])
            frames.append(
                can.Message(arbitration_id=frame_id, data=payload(dlc), is_extended_id=True)
            )
        elif roll < 0.31:
            kind = "error"
            frames.append(
                can.Message(
                    arbitration_id=rng.getrandbits(11),
                    is_error_frame=True,
                    dlc=8,
                    data=payload(8),
                    is_extended_id=False,
                )
            )
        else:
            name = rng.choice(sorted(matrix))
            frame_id = matrix[name]
            roll = rng.random()
            if roll < 0.25:
                kind = "short"  # the matrix id with a DLC below 8
                msg = can.Message(
                    arbitration_id=frame_id, data=payload(rng.randint(0, 7)), is_extended_id=False
                )
                reason = "dlc"
            elif roll < 0.30:
                kind = "remote"
                msg = can.Message(
                    arbitration_id=frame_id,
                    is_remote_frame=True,
                    dlc=rng.randint(0, 8),
                    is_extended_id=False,
                )
                reason = "dlc"
            elif roll < 0.65 or name != COMMAND:
                kind = "bad_crc"  # random payload, its CRC made wrong for sure
                data = bytearray(payload(8))
                crc = compute_profile2_crc(data, codec.data_ids(name)[data[1] & 0x0F])
                data[0] = crc ^ rng.randint(1, 255)
                msg = can.Message(arbitration_id=frame_id, data=data, is_extended_id=False)
                reason = "crc"
            elif roll < 0.75:
                kind = "range"  # protected, but a duty above 100 %
                msg = codec.encode(
                    COMMAND,
                    {
                        "PCSV_Duty": rng.uniform(100.5, 655.0),
                        "SOL_Duty": rng.uniform(0, 100),
                        "Cmd_Tick": rng.randrange(PROBE_TICK),
                    },
                    counter=rng.randrange(16),
                    check_range=False,
                )
                reason = "range"
            else:
                kind = "random_counter"  # a valid command with a random E2E counter
                counter = rng.randrange(16)
                msg = codec.encode(
                    COMMAND,
                    {
                        "PCSV_Duty": round(rng.uniform(10, 30), 2),
                        "SOL_Duty": round(rng.uniform(0, 100), 2),
                        "Cmd_Tick": rng.randrange(PROBE_TICK),
                    },
                    counter=counter,
                )
                if counters.check(counter) == "repeated":
                    observer["counter"] += 1
                before = tcu_model.stats.rej_counter
                if tcu_model.receive(msg, 0.0) is not None:
                    tcu["Cmd_Accepted"] += 1
                    answers += 1
                    applied = tcu_model.last_command
                    last_applied_counter = counter
                tcu["Rej_Counter"] += tcu_model.stats.rej_counter - before
                reason = None
            frames.append(msg)
            if reason is not None:
                if frame_id == command_id:
                    tcu[{"dlc": "Rej_DLC", "crc": "Rej_CRC", "range": "Rej_Range"}[reason]] += 1
                if frame_id in observer_ids:
                    observer[reason] += 1
        kinds[kind] += 1
    return FloodPlan(
        frames,
        kinds,
        tcu,
        observer,
        answers,
        last_applied_counter,
        None if applied is None else applied.tick,
    )


def frame_key(msg: can.Message) -> tuple:
    """What a candump ``.log`` keeps of a frame: python-can writes a remote frame without its
    DLC and an error frame without its id and data (their flags only)."""
    if msg.is_error_frame:
        return ("error",)
    if msg.is_remote_frame:
        return msg.arbitration_id, msg.is_extended_id, "remote"
    return msg.arbitration_id, msg.is_extended_id, msg.dlc, bytes(msg.data)


# -- the run ---------------------------------------------------------------------------


@dataclass
class FloodResult:
    """Everything :func:`run_flood` observed; times in seconds from the first flood frame."""

    plan: FloodPlan
    send_s: float
    hub_relayed: int
    #: Seconds from the first flood frame until each daemon was through the flood.
    done_s: dict[str, float]
    probes: int
    obs_pressure_frames: int
    obs_pressure_expected: int
    cmd_stats: dict[str, int]
    cmd_stats_expected: dict[str, int]
    obs_status: dict[str, float]
    tcu_summary: str
    tcu_code: int
    observer_summary: str
    observer_code: int
    observer_counts: dict[str, int]
    observer_inputs_logged: int
    logger_code: int
    logger_said: int
    frames_in_log: int
    flood_in_log_in_order: bool
    daemons_alive_after_flood: dict[str, bool] = field(default_factory=dict)

    @property
    def rate(self) -> float:
        return len(self.plan.frames) / self.send_s


def _wait(condition, what: str, timeout: float, poll: float = 0.01):
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(poll)


def _is_subsequence(needles: list, haystack) -> bool:
    it = iter(haystack)
    return all(any(x == y for y in it) for x in needles)


def _parse_counts(text: str) -> dict[str, int]:
    """``frames processed 12, rejected 3 (crc 2, dlc 1)`` -> ``{"processed": 12, "crc": 2}``."""
    match = re.search(r"frames processed (\d+), rejected (\d+) \(([^)]*)\)", text)
    if match is None:
        return {}
    counts = {"processed": int(match[1]), "rejected": int(match[2])}
    for part in match[3].split(","):
        words = part.split()
        if len(words) == 2 and words[1].isdigit():
            counts[words[0]] = int(words[1])
    return counts


class _Probe:
    """Valid lockstep commands after the flood, continuing the TCU's E2E counter sequence."""

    def __init__(self, bus: can.BusABC, codec: Codec, last_counter: int | None) -> None:
        self.bus, self.codec = bus, codec
        self.counter = 0 if last_counter is None else (last_counter + 1) % 16
        self.tick = PROBE_TICK
        self.sent = 0
        self.pressure_id, self.stats_id = codec.frame_id(PRESSURE), codec.frame_id(CMD_STATS)
        self.obs_id = codec.frame_id("OBS_Pressure")
        self.obs_status_id = codec.frame_id("OBS_Status")
        self.obs_pressure = 0
        self.obs_status: dict | None = None
        self.last_cmd_stats: dict | None = None

    def send(self) -> int:
        tick = self.tick
        self.bus.send(
            self.codec.encode(
                COMMAND,
                {"PCSV_Duty": 20.0, "SOL_Duty": 50.0, "Cmd_Tick": tick},
                counter=self.counter,
            )
        )
        self.counter = (self.counter + 1) % 16
        self.tick += 1
        self.sent += 1
        return tick

    def pump(self, timeout: float, until, idle=None) -> None:
        """Receive (counting what the daemons send) until ``until(msg)`` is true.

        ``idle(None)`` is asked too when nothing arrived for 10 ms.
        """
        deadline = time.monotonic() + timeout
        while (remaining := deadline - time.monotonic()) > 0:
            msg = self.bus.recv(min(remaining, 0.01))
            if msg is None:
                if idle is not None and idle(None):
                    return
                continue
            if msg.arbitration_id == self.obs_id:
                self.obs_pressure += 1
            elif msg.arbitration_id == self.obs_status_id:
                self.obs_status = self.codec.decode(msg).signals
            elif msg.arbitration_id == self.stats_id:
                self.last_cmd_stats = self.codec.decode(msg).signals
            if until(msg):
                return
        raise TimeoutError(f"no answer within {timeout:g} s")

    def answered(self, tick: int):
        def check(msg: can.Message) -> bool:
            if msg.arbitration_id != self.pressure_id:
                return False
            try:
                return int(self.codec.decode(msg).signals["Step_Tick"]) == tick
            except Exception:
                return False

        return check


def run_flood(
    workdir: Path, n: int = 100_000, seed: int = 1, timeout: float = 120.0, report=lambda line: None
) -> FloodResult:
    """Start hub, logger, observer and lockstep TCU, flood them, probe them, stop them; return
    what was seen."""
    codec = Codec()
    log_path = workdir / "flood.log"
    models = write_models(workdir / "models")
    with HubProcess() as hub, Supervisor(ready_timeout=90.0, stop_timeout=30.0) as sup:
        bus_args = ["-i", "rig_hub", "-c", hub.channel]
        # The logger joins first: every frame the hub relays from now on is on the bus while it
        # listens.
        logger = sup.start_rig("rig log", ["log", *bus_args, "-o", str(log_path)])
        observer = sup.start_rig("rig observe", ["observe", *bus_args, "--models", str(models)])
        _wait(lambda: hub_stats(hub.channel)["clients"] >= 2, "the observer on the hub", 30)
        with HubBus(hub.channel) as bus:
            _wait(lambda: hub_stats(hub.channel)["clients"] >= 3, "the flood sender on the hub", 30)
            tcu = sup.start_rig(
                "rig tcu",
                ["tcu", *bus_args, "--clock", "lockstep", "--timeout-ms", "600000"],
            )
            status_id = codec.frame_id(STATUS)
            probe = _Probe(bus, codec, None)
            probe.pump(30, lambda m: m.arbitration_id == status_id)  # the TCU's power-up status
            for _ in range(3):  # the TCU answers before the flood, and the observer answers those
                probe.pump(10, probe.answered(probe.send()))
            probe.pump(10, lambda m: probe.obs_pressure >= probe.sent)
            plan = build_flood(
                n, seed, codec, last_counter=(probe.counter - 1) % 16, last_tick=probe.tick - 1
            )
            report(f"flood of {n} frames: {dict(sorted(plan.kinds.items()))}")
            frames, send = plan.frames, bus.send
            start = time.monotonic()
            for msg in frames:
                send(msg)
            send_s = time.monotonic() - start
            relayed_after_flood = hub_stats(hub.channel)["frames_relayed"]
            report(f"sent in {send_s:.2f} s ({n / send_s:,.0f} frames/s)")
            # The TCU handles frames in order: its answer to this probe means the flood is behind
            # it.
            # Every valid TCU_Pressure gets one OBS_Pressure: the observer is through once all came.
            # The logger is through once its file holds every frame relayed so far.
            probe.counter = (
                (plan.last_counter + 1) % 16 if plan.last_counter is not None else probe.counter
            )
            if plan.last_tick is not None:
                probe.tick = plan.last_tick + 1
            answered = probe.answered(probe.send())
            answers_expected = probe.sent + plan.answers
            done: dict[str, float] = {}
            next_look = 0.0

            def through(msg: can.Message | None) -> bool:
                nonlocal next_look
                now = time.monotonic()
                if "rig tcu" not in done and msg is not None and answered(msg):
                    done["rig tcu"] = now - start
                if "rig observe" not in done and probe.obs_pressure >= answers_expected:
                    done["rig observe"] = now - start
                if "rig log" not in done and now >= next_look:
                    next_look = now + 0.05
                    if _lines(log_path) >= relayed_after_flood:
                        done["rig log"] = now - start
                return len(done) == 3

            probe.pump(timeout, through, idle=through)
            alive = {child.name: child.returncode is None for child in (tcu, observer, logger)}
            # Probe up to a multiple of ten steps: TCU_CmdStats follows that step's answer.
            probe.last_cmd_stats = None
            while True:
                probe.pump(10, probe.answered(probe.send()))
                if (plan.answers + probe.sent) % 10 == 0:
                    break
            probe.pump(10, lambda m: probe.last_cmd_stats is not None)
            cmd_stats = dict(probe.last_cmd_stats)
            expected = dict(plan.tcu)
            expected["Cmd_Accepted"] += probe.sent
            expected_on_bus = {k: v % (1 << CMD_STATS_BITS[k]) for k, v in expected.items()}
            # The observer has answered the last probe: the next OBS_Status holds its final counts.
            obs_pressure_expected = probe.sent + plan.answers
            probe.pump(10, lambda m: probe.obs_pressure >= obs_pressure_expected)
            probe.obs_status = None
            probe.pump(10, lambda m: probe.obs_status is not None)
            obs_status = dict(probe.obs_status)
            obs_pressure_frames = probe.obs_pressure
            tcu_code = sup.stop(tcu)
            tcu_summary = next((line for line in tcu.output() if "commands accepted" in line), "")
            observer_code = sup.stop(observer)
            observer_summary = next(
                (line for line in observer.output() if "stopped: frames processed" in line), ""
            )
            # A last marker through the hub: every frame before it has reached the logger's socket.
            bus.send(can.Message(arbitration_id=0x7FF, data=b"END", is_extended_id=False))
        relayed = _wait(
            lambda: (s := hub_stats(hub.channel))["clients"] == 1 and s["frames_relayed"],
            "the other clients to leave",
            30,
        )
        _wait(
            lambda: _lines(log_path) >= relayed,
            "the logger to write the last frame",
            timeout,
            poll=0.05,
        )
        logger_code = sup.stop(logger)
        said = re.search(r"(\d+) frames recorded", "\n".join(logger.output()))
    logged = list(read_frames(log_path))
    observer_inputs = sum(
        1
        for m in logged
        if m.arbitration_id
        in (codec.frame_id(COMMAND), codec.frame_id(PRESSURE), codec.frame_id(STATUS))
        and not m.is_extended_id
        and not m.is_error_frame
    )
    in_order = _is_subsequence([frame_key(m) for m in frames], (frame_key(m) for m in logged))
    return FloodResult(
        plan=plan,
        send_s=send_s,
        hub_relayed=relayed,
        done_s=done,
        probes=probe.sent,
        obs_pressure_frames=obs_pressure_frames,
        obs_pressure_expected=obs_pressure_expected,
        cmd_stats={k: int(v) for k, v in cmd_stats.items()},
        cmd_stats_expected=expected_on_bus,
        obs_status=obs_status,
        tcu_summary=tcu_summary,
        tcu_code=tcu_code,
        observer_summary=observer_summary,
        observer_code=observer_code,
        observer_counts=_parse_counts(observer_summary),
        observer_inputs_logged=observer_inputs,
        logger_code=logger_code,
        logger_said=int(said[1]) if said else -1,
        frames_in_log=len(logged),
        flood_in_log_in_order=in_order,
        daemons_alive_after_flood=alive,
    )


def _lines(path: Path) -> int:
    try:
        return path.read_bytes().count(b"\n")
    except FileNotFoundError:
        return 0


# -- fairness: the latency of legitimate frames behind a flood ---------------------------

#: A flooder process: joins, then sends batches of valid frames as fast as the hub takes them.
FLOODER = r"""
import socket, sys, time
from rig.bus.protocol import CTRL_HELLO, RECORD, control_record
host, port, rate = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
sock = socket.create_connection((host, port))
sock.sendall(control_record(CTRL_HELLO, b"\x00"))
batch = b"".join(RECORD.pack(0.0, 0x100 + i % 0x400, 0, 8, bytes(8)) for i in range(100))
period, due = (100 / rate if rate > 0 else 0.0), time.monotonic()
try:
    while True:
        sock.sendall(batch)
        due += period
        if (wait := due - time.monotonic()) > 0:
            time.sleep(wait)
except OSError:
    pass
"""

PROBE_ID = 0x7F0
_SENT = struct.Struct("<d")


@dataclass
class FairnessResult:
    """Latencies (s) of the prober's frames, and the flood the hub relayed meanwhile.

    ``to_hub``: from sending to the hub's arrival stamp (how long the hub left the frame
    waiting behind others); ``latencies``: from sending to receiving it back, behind the
    flood the prober reads too.
    """

    label: str
    to_hub: list[float]
    latencies: list[float]
    lost: int
    flood_rate: float
    stats: dict
    prober_dropped: bool

    def line(self) -> str:
        def figures(seconds: list[float]) -> str:
            ms = sorted(1e3 * x for x in seconds)
            if not ms:
                return f"{'-':>7} {'-':>7} {'-':>7}"
            p99 = ms[min(len(ms) - 1, int(0.99 * len(ms)))]
            return f"{statistics.median(ms):>7.2f} {p99:>7.2f} {ms[-1]:>7.2f}"

        return (
            f"{self.label:<34} {figures(self.to_hub)}  {figures(self.latencies)} "
            f"{len(self.latencies):>6} "
            f"{self.lost:>5} {self.flood_rate:>12,.0f} {self.stats.get('throttled', 0):>9} "
            f"{self.stats.get('slow_client_disconnects', 0):>6}"
            + ("  prober disconnected as too slow" if self.prober_dropped else "")
        )


def run_fairness(
    label: str,
    seconds: float,
    stalled: int,
    flood_rate: float,
    max_rate: float | None,
    burst: int | None,
) -> FairnessResult:
    """One run: a hub with the given bounds, ``stalled`` silent clients, a flooder sending
    ``flood_rate`` frames/s (0: as fast as the hub takes them), a prober."""
    with HubProcess(max_rate=max_rate, burst=burst) as hub:
        silent = []
        for _ in range(stalled):
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            sock.connect((hub.host, hub.port))
            sock.sendall(control_record(CTRL_HELLO, b"\x00"))  # ... and never reads
            silent.append(sock)
        prober = HubBus(hub.channel, receive_own_messages=True)
        flooder = subprocess.Popen(
            [sys.executable, "-c", FLOODER, hub.host, str(hub.port), str(flood_rate)]
        )
        latencies: list[float] = []
        to_hub: list[float] = []
        sent = 0
        dropped = False
        try:
            _wait(lambda: hub_stats(hub.channel)["frames_relayed"] > 10_000, "the flood", 30)
            relayed_before, started = hub_stats(hub.channel)["frames_relayed"], time.monotonic()
            next_probe = started
            probe = can.Message(arbitration_id=PROBE_ID, is_extended_id=False, dlc=8)
            while (now := time.monotonic()) < started + seconds:
                try:
                    if now >= next_probe:
                        probe.data = bytearray(_SENT.pack(time.time()))
                        prober.send(probe)
                        sent += 1
                        next_probe += 0.01
                    msg = prober.recv(max(0.0, next_probe - time.monotonic()))
                except can.CanOperationError:
                    dropped = True  # the hub found the prober too slow for the flood
                    break
                if msg is not None and msg.arbitration_id == PROBE_ID and not msg.is_rx:
                    sent_at = _SENT.unpack(msg.data)[0]
                    latencies.append(time.time() - sent_at)
                    to_hub.append(msg.timestamp - sent_at)
            stats = hub_stats(hub.channel)
            rate = (stats["frames_relayed"] - relayed_before) / (time.monotonic() - started)
        finally:
            flooder.kill()
            flooder.wait()
            prober.shutdown()
            for sock in silent:
                sock.close()
    return FairnessResult(label, to_hub, latencies, sent - len(latencies), rate, stats, dropped)


def fairness_main(seconds: float, stalled: int, flood_rate: float) -> int:
    off, on = (1e12, 1_000_000_000), (None, None)
    runs = [
        run_fairness("bounds off (the relay as it was)", seconds, stalled, flood_rate, *off),
        run_fairness("per-client bounds (defaults)", seconds, stalled, flood_rate, *on),
    ]
    flood = f"{flood_rate:,.0f} frames/s" if flood_rate > 0 else "as fast as the hub takes"
    print(
        f"{stalled} stalled clients, a flood of {flood}, a probe every 10 ms for {seconds:g} s; "
        "probe latency in ms (median, p99, max)"
    )
    print(
        f"{'hub':<34} {'sent -> stamped by the hub':^23}  {'sent -> received back':^23} "
        f"{'probes':>6} {'lost':>5} {'flood fr/s':>12} {'throttled':>9} {'slow':>6}"
    )
    for run in runs:
        print(run.line())
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=100_000)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument(
        "--fairness", action="store_true", help="measure probe latency behind a flood instead"
    )
    parser.add_argument("--seconds", type=float, default=5.0, help="--fairness: probing time")
    parser.add_argument("--stalled", type=int, default=50, help="--fairness: silent clients")
    parser.add_argument(
        "--flood-rate",
        type=float,
        default=50_000,
        help="--fairness: frames/s the flooder tries to send (0: as fast as the hub takes them)",
    )
    args = parser.parse_args(argv)
    if args.fairness:
        return fairness_main(args.seconds, args.stalled, args.flood_rate)
    with tempfile.TemporaryDirectory(prefix="rig-flood-") as tmp:
        result = run_flood(Path(tmp), args.frames, args.seed, report=print)
    plan = result.plan
    print(
        f"flood: {len(plan.frames)} frames sent in {result.send_s:.2f} s = "
        f"{result.rate:,.0f} frames/s "
        f"({result.rate / 8000:.1f}x a saturated 1 Mbit/s bus)"
    )
    print(f"{'daemon':<12} {'through the flood after':>24}  counted")
    print(
        f"{'rig tcu':<12} {result.done_s['rig tcu']:>22.2f} s  TCU_CmdStats {result.cmd_stats} "
        f"(expected {result.cmd_stats_expected}); {result.tcu_summary}"
    )
    print(
        f"{'rig observe':<12} {result.done_s['rig observe']:>22.2f} s  {result.observer_counts} "
        f"(rejects expected {plan.observer}, counter at most); OBS_Status {result.obs_status}"
    )
    print(
        f"{'rig log':<12} {result.done_s['rig log']:>22.2f} s  "
        f"{result.frames_in_log} frames in the log, "
        f"{result.hub_relayed} relayed by the hub, flood in order: {result.flood_in_log_in_order}"
    )
    print(
        json.dumps(
            {
                "alive_after_flood": result.daemons_alive_after_flood,
                "exit_codes": {
                    "tcu": result.tcu_code,
                    "observe": result.observer_code,
                    "log": result.logger_code,
                },
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
