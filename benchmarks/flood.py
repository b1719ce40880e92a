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

``tests/test_reliability_flood.py`` runs :func:`run_flood` and asserts on its result.
"""

from __future__ import annotations

import argparse
import json
import random
import re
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
from rig.bus.hub import HubProcess  # noqa: E402
from rig.bus.service import hub_stats  # noqa: E402
from rig.campaign import Supervisor  # noqa: E402
from rig.codec import Codec  # noqa: E402
from rig.ident import CombinedModel, DelayStructure, NarxModel, Normalisation, save_model  # noqa: E402
from rig.logio import read_frames  # noqa: E402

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


def build_flood(n: int, seed: int, codec: Codec, last_counter: int | None = None) -> FloodPlan:
    """``n`` random frames; the expected counts follow from how each one was made."""
    rng = random.Random(seed)
    matrix = {name: codec.frame_id(name) for name in codec.message_names}
    command_id = matrix[COMMAND]
    observer_ids = {matrix[COMMAND], matrix[PRESSURE], matrix[STATUS]}
    foreign_ids = [i for i in range(0x800) if i not in matrix.values()]
    counters = _CounterModel(last_counter)
    tcu = dict.fromkeys(CMD_STATS_BITS, 0)
    observer = {"crc": 0, "dlc": 0, "range": 0, "counter": 0}
    kinds: Counter = Counter()
    frames: list[can.Message] = []
    answers = 0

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
                verdict = counters.check(counter)
                if verdict == "repeated":
                    tcu["Rej_Counter"] += 1
                    observer["counter"] += 1
                else:
                    tcu["Cmd_Accepted"] += 1
                    answers += 1
                    if verdict == "skipped":
                        tcu["Rej_Counter"] += 1
                reason = None
            frames.append(msg)
            if reason is not None:
                if frame_id == command_id:
                    tcu[{"dlc": "Rej_DLC", "crc": "Rej_CRC", "range": "Rej_Range"}[reason]] += 1
                if frame_id in observer_ids:
                    observer[reason] += 1
        kinds[kind] += 1
    return FloodPlan(frames, kinds, tcu, observer, answers, counters.last)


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
    """``frames processed 12, rejected 3 (crc 2, dlc 1)`` -> ``{"processed": 12, "crc": 2, ...}``."""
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
    """Start hub, logger, observer and lockstep TCU, flood them, probe them, stop them; return what was seen."""
    codec = Codec()
    log_path = workdir / "flood.log"
    models = write_models(workdir / "models")
    with HubProcess() as hub, Supervisor(ready_timeout=90.0, stop_timeout=30.0) as sup:
        bus_args = ["-i", "rig_hub", "-c", hub.channel]
        # The logger joins first: every frame the hub relays from now on is on the bus while it listens.
        logger = sup.start_rig(
            "rig log", ["log", *bus_args, "-o", str(log_path)], ready=r"rig log: ready"
        )
        observer = sup.start_rig(
            "rig observe", ["observe", *bus_args, "--models", str(models)], ready=r"observing on"
        )
        _wait(lambda: hub_stats(hub.channel)["clients"] >= 2, "the observer on the hub", 30)
        with HubBus(hub.channel) as bus:
            _wait(lambda: hub_stats(hub.channel)["clients"] >= 3, "the flood sender on the hub", 30)
            tcu = sup.start_rig(
                "rig tcu",
                ["tcu", *bus_args, "--clock", "lockstep", "--timeout-ms", "600000"],
                ready=r"rig tcu: ready",
            )
            status_id = codec.frame_id(STATUS)
            probe = _Probe(bus, codec, None)
            probe.pump(30, lambda m: m.arbitration_id == status_id)  # the TCU's power-up status
            for _ in range(3):  # the TCU answers before the flood, and the observer answers those
                probe.pump(10, probe.answered(probe.send()))
            probe.pump(10, lambda m: probe.obs_pressure >= probe.sent)
            plan = build_flood(n, seed, codec, last_counter=(probe.counter - 1) % 16)
            report(f"flood of {n} frames: {dict(sorted(plan.kinds.items()))}")
            frames, send = plan.frames, bus.send
            start = time.monotonic()
            for msg in frames:
                send(msg)
            send_s = time.monotonic() - start
            relayed_after_flood = hub_stats(hub.channel)["frames_relayed"]
            report(f"sent in {send_s:.2f} s ({n / send_s:,.0f} frames/s)")
            # The TCU handles frames in order: its answer to this probe means the flood is behind it.
            # Every valid TCU_Pressure gets one OBS_Pressure: the observer is through once all came.
            # The logger is through once its file holds every frame relayed so far.
            probe.counter = (
                (plan.last_counter + 1) % 16 if plan.last_counter is not None else probe.counter
            )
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=100_000)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="rig-flood-") as tmp:
        result = run_flood(Path(tmp), args.frames, args.seed, report=print)
    plan = result.plan
    print(
        f"flood: {len(plan.frames)} frames sent in {result.send_s:.2f} s = {result.rate:,.0f} frames/s "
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
        f"{'rig log':<12} {result.done_s['rig log']:>22.2f} s  {result.frames_in_log} frames in the log, "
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
