"""The rig as separate processes on the loopback hub: rig tcu, rig excite and rig log.

The log is checked with plain python-can and cantools (not the rig's codec): it
decodes, its E2E CRCs verify, and in lockstep every command has exactly one
answer with contiguous ticks. Failsafe, bus loss and a hypothesis fuzz run
against a live TCU process.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import can
import cantools
import numpy as np
import pytest
from cantools.autosar import check_profile2_crc
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import rig
from rig.bus import open_bus
from rig.bus.hub_process import HubProcess
from rig.bus.socketcan import interface_exists, socketcan_supported
from rig.campaign import Supervisor
from rig.codec import Codec
from rig.plant import simulate
from rig.profiles import build_profile

pytestmark = pytest.mark.slow

COMMAND_ID, PRESSURE_ID, STATUS_ID, CMD_STATS_ID = 0x100, 0x200, 0x300, 0x301


@pytest.fixture
def hub(isolated):
    with HubProcess() as process:
        yield process


@pytest.fixture
def supervisor():
    with Supervisor(ready_timeout=60.0) as sup:
        yield sup


def hub_args(hub) -> list[str]:
    return ["-i", "rig_hub", "-c", hub.channel]


def wait_for(
    bus: can.BusABC, frame_id: int, timeout: float = 30.0, where=lambda msg: True
) -> can.Message:
    deadline = time.monotonic() + timeout
    while (remaining := deadline - time.monotonic()) > 0:
        msg = bus.recv(remaining)
        if msg is not None and msg.arbitration_id == frame_id and where(msg):
            return msg
    raise AssertionError(f"no frame 0x{frame_id:X} within {timeout} s")


def run_rig(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "rig", *args], capture_output=True, text=True, timeout=timeout
    )


class PlainDbc:
    """The DBC through plain cantools: decode and E2E profile 2 CRC check, no rig code."""

    def __init__(self) -> None:
        self.db = cantools.database.load_file(str(rig.DBC_PATH), strict=True)
        self.data_ids = {
            message.frame_id: [
                int(x, 0) for x in message.dbc.attributes["E2E_DataIDList"].value.split(",")
            ]
            for message in self.db.messages
        }

    def decode(self, msg: can.Message) -> dict:
        payload = bytes(msg.data)
        data_id = self.data_ids[msg.arbitration_id][payload[1] & 0x0F]
        assert check_profile2_crc(payload, data_id), (
            f"bad E2E CRC in frame 0x{msg.arbitration_id:X}"
        )
        return self.db.decode_message(msg.arbitration_id, payload, decode_choices=False)


def test_lockstep_experiment_over_the_bus(hub, supervisor, isolated):
    """TCU, logger and sender as processes: nothing lost, CRCs verify, result equals simulate's."""
    log_path = isolated / "exp.log"
    profile = build_profile("multisine", duration=3.0, seed=4, n_sines=8)
    logger = supervisor.start_rig("rig log", ["log", *hub_args(hub), "-o", str(log_path)])
    with open_bus(None, interface="rig_hub", channel=hub.channel) as bus:
        tcu = supervisor.start_rig(
            "rig tcu", ["tcu", *hub_args(hub), "--clock", "lockstep", "--seed", "7"]
        )
        wait_for(bus, STATUS_ID)  # the TCU's power-up status: it is on the bus
        done = run_rig(
            "excite",
            "multisine",
            "--duration",
            "3",
            "--seed",
            "4",
            "--n-sines",
            "8",
            *hub_args(hub),
            "--no-progress",
        )
    assert done.returncode == 0, done.stderr
    assert "300 TCU_Pressure answers" in done.stderr
    assert supervisor.stop(tcu) == 0
    assert "commands accepted 300, rejected 0" in "\n".join(tcu.output())
    time.sleep(0.3)
    assert supervisor.stop(logger) == 0

    plain = PlainDbc()
    commands, answers, order = [], [], []
    with can.LogReader(str(log_path)) as reader:
        for msg in reader:
            signals = plain.decode(msg)  # every frame on the bus decodes and its CRC verifies
            if msg.arbitration_id == COMMAND_ID:
                commands.append(signals)
                order.append(("cmd", signals["Cmd_Tick"]))
            elif msg.arbitration_id == PRESSURE_ID:
                answers.append(signals)
                order.append(("ans", signals["Step_Tick"]))
    assert [c["Cmd_Tick"] for c in commands] == list(range(300))
    assert [a["Step_Tick"] for a in answers] == list(range(300))
    answered = {tick: i for i, (kind, tick) in enumerate(order) if kind == "ans"}
    assert all(order.index(("cmd", tick)) < answered[tick] for tick in range(300))
    assert not any(a["Failsafe_Active"] or a["Cmd_Rejected"] for a in answers)
    expected = simulate(profile, seed=7)
    np.testing.assert_allclose([a["P_Eff"] for a in answers], expected.p_eff, atol=6e-4)
    np.testing.assert_allclose([a["P_Line"] for a in answers], expected.p_line, atol=6e-4)
    np.testing.assert_allclose([c["SOL_Duty"] for c in commands], profile.sol_duty, atol=6e-3)


def test_excite_without_tcu_fails_clearly(hub):
    done = run_rig(
        "excite", "const", "--duration", "1", *hub_args(hub), "--timeout", "0.3", "--no-progress"
    )
    assert done.returncode != 0
    assert (
        "no TCU_Pressure answer to step 0 within 0.3 s: is rig tcu running with --clock lockstep?"
        in done.stderr
    )
    assert "Traceback" not in done.stderr


def test_failsafe_engages_after_timeout_and_recovers(hub, supervisor):
    """Realtime: failsafe before the first command, off while commands flow, on 50 ms after."""
    codec = Codec()
    received: list[can.Message] = []
    with open_bus(None, interface="rig_hub", channel=hub.channel) as bus:
        tcu = supervisor.start_rig(
            "rig tcu", ["tcu", *hub_args(hub), "--clock", "realtime"], stop_signal=signal.SIGINT
        )  # SIGINT stops it as cleanly as SIGTERM
        wait_for(bus, STATUS_ID)
        for seconds, sending in (
            (0.3, False),
            (0.6, True),
            (0.6, False),
            (0.6, True),
            (0.3, False),
        ):
            end = next_send = time.monotonic()
            end += seconds
            while (now := time.monotonic()) < end:
                if sending and now >= next_send:
                    bus.send(
                        codec.encode(
                            "HIL_DutyCmd", {"PCSV_Duty": 20.0, "SOL_Duty": 80.0, "Cmd_Tick": 0}
                        )
                    )
                    next_send += 0.01
                wake = min(end, next_send) if sending else end
                if (msg := bus.recv(max(0.0, wake - time.monotonic()))) is not None:
                    received.append(msg)
    assert supervisor.stop(tcu) == 0
    pressure = [
        (m.timestamp, codec.decode(m).signals) for m in received if m.arbitration_id == PRESSURE_ID
    ]
    assert all(p["Cmd_Timeout"] == p["Failsafe_Active"] for _, p in pressure)
    states = [int(p["Failsafe_Active"]) for _, p in pressure]
    runs = [state for i, state in enumerate(states) if i == 0 or state != states[i - 1]]
    # failsafe before any command, off while commands flow, on in the pause, off, on at the end
    assert is_subsequence([1, 0, 1, 0, 1], runs), runs
    ticks = [int(p["Step_Tick"]) for _, p in pressure]
    assert ticks == list(range(ticks[0], ticks[0] + len(ticks)))  # one frame per step, none skipped
    summary = "\n".join(tcu.output())
    assert "step jitter p50" in summary and "in failsafe" in summary


def is_subsequence(needle: list, haystack: list) -> bool:
    it = iter(haystack)
    return all(any(x == y for y in it) for x in needle)


def test_tcu_exits_nonzero_when_the_bus_is_lost(isolated, supervisor):
    with HubProcess() as hub:
        tcu = supervisor.start_rig("rig tcu", ["tcu", *hub_args(hub), "--clock", "lockstep"])
        hub.kill()
    tcu.popen.wait(30)
    assert tcu.returncode == 3
    assert "bus lost" in tcu.last_words() or any("bus lost" in line for line in tcu.output())


# -- fuzz ---------------------------------------------------------------------------

FAULTS = ("foreign", "random_payload", "bad_crc", "short", "remote", "range", "repeated", "skipped")


class FuzzSender:
    """Drives a lockstep TCU with valid probes and faulty frames; keeps the expected counts."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.codec = Codec()
        self.plain = PlainDbc()
        self.counter = 0  # the next in-sequence counter
        self.last_valid: can.Message | None = None
        self.tick = 0
        self.expected = {
            "Cmd_Accepted": 0,
            "Rej_CRC": 0,
            "Rej_Counter": 0,
            "Rej_DLC": 0,
            "Rej_Range": 0,
        }

    def frame(self, counter: int, pcsv: float = 20.0, check_range: bool = True) -> can.Message:
        return self.codec.encode(
            "HIL_DutyCmd",
            {"PCSV_Duty": pcsv, "SOL_Duty": 50.0, "Cmd_Tick": self.tick},
            counter=counter,
            check_range=check_range,
        )

    def valid(self, counter: int | None = None) -> None:
        """Send one applied command and wait for its answer."""
        counter = self.counter if counter is None else counter
        msg = self.frame(counter)
        self.bus.send(msg)
        tick = self.tick
        wait_for(
            self.bus,
            PRESSURE_ID,
            10.0,
            where=lambda m: self.codec.decode(m).signals["Step_Tick"] == tick,
        )
        self.expected["Cmd_Accepted"] += 1
        self.last_valid = msg
        self.counter = (counter + 1) % 16
        self.tick += 1

    def fault(
        self, kind: str, data: bytes, dlc: int, frame_id: int, extended: bool, skip: int
    ) -> None:
        good = self.frame(self.counter)
        if kind == "foreign":
            msg = can.Message(arbitration_id=frame_id, data=data[:dlc], is_extended_id=extended)
        elif kind == "random_payload":
            payload = data.ljust(8, b"\0")
            assume(
                not check_profile2_crc(payload, self.plain.data_ids[COMMAND_ID][payload[1] & 0x0F])
            )
            msg = can.Message(arbitration_id=COMMAND_ID, data=payload, is_extended_id=False)
            self.expected["Rej_CRC"] += 1
        elif kind == "bad_crc":
            payload = bytearray(good.data)
            payload[0] ^= data[0] or 1
            msg = can.Message(arbitration_id=COMMAND_ID, data=payload, is_extended_id=False)
            self.expected["Rej_CRC"] += 1
        elif kind == "short":
            msg = can.Message(
                arbitration_id=COMMAND_ID, data=bytes(good.data)[: dlc % 8], is_extended_id=False
            )
            self.expected["Rej_DLC"] += 1
        elif kind == "remote":
            msg = can.Message(
                arbitration_id=COMMAND_ID, is_remote_frame=True, dlc=dlc, is_extended_id=False
            )
            self.expected["Rej_DLC"] += 1
        elif kind == "range":
            msg = self.frame(self.counter, pcsv=100.5 + data[0], check_range=False)
            self.expected["Rej_Range"] += 1
        elif kind == "repeated":
            if self.last_valid is None:
                return
            msg = self.last_valid
            self.expected["Rej_Counter"] += 1
        else:  # skipped: counted; applied and answered within MaxDeltaCounter, else rejected
            self.expected["Rej_Counter"] += 1
            counter = (self.counter + skip) % 16
            if skip < self.codec.max_delta_counter("HIL_DutyCmd"):
                self.valid(counter)
                return
            msg = self.frame(counter)
        self.bus.send(msg)

    def read_stats(self) -> dict:
        """Probe up to a multiple of ten steps, then read the TCU_CmdStats sent with that step."""
        self.valid()
        while self.expected["Cmd_Accepted"] % 10:
            self.valid()
        return self.codec.decode(wait_for(self.bus, CMD_STATS_ID, 10.0)).signals


def test_fuzz_tcu_keeps_answering_and_counts_rejects(hub, supervisor):
    # a long command timeout: no counter re-synchronisation between examples
    with open_bus(None, interface="rig_hub", channel=hub.channel) as bus:
        tcu = supervisor.start_rig(
            "rig tcu", ["tcu", *hub_args(hub), "--clock", "lockstep", "--timeout-ms", "600000"]
        )
        wait_for(bus, STATUS_ID)
        sender = FuzzSender(bus)
        sender.valid()

        @settings(
            max_examples=60, deadline=None, suppress_health_check=list(HealthCheck), database=None
        )
        @given(
            st.lists(
                st.tuples(
                    st.sampled_from(FAULTS),
                    st.binary(min_size=1, max_size=8),
                    st.integers(0, 8),
                    st.integers(0, 0x7FF).filter(lambda i: i != COMMAND_ID),
                    st.booleans(),
                    st.integers(1, 14),
                ),
                min_size=1,
                max_size=6,
            )
        )
        def fuzz(faults):
            for fault in faults:
                sender.fault(*fault)
            sender.valid()  # it still answers a valid command after any of it

        fuzz()
        stats = sender.read_stats()
    assert stats == sender.expected
    assert tcu.returncode is None  # still running
    assert supervisor.stop(tcu) == 0


@pytest.mark.skipif(
    not (socketcan_supported() and interface_exists("vcan0")),
    reason="no SocketCAN vcan0 on this machine (run `rig bus up` where SocketCAN exists)",
)
def test_lockstep_over_socketcan_vcan0(supervisor, tmp_path):
    args = ["-i", "socketcan", "-c", "vcan0"]
    with can.Bus(interface="socketcan", channel="vcan0") as bus:
        tcu = supervisor.start_rig("rig tcu", ["tcu", *args, "--clock", "lockstep"])
        wait_for(bus, STATUS_ID)
        done = run_rig("excite", "const", "--duration", "1", *args, "--no-progress")
    assert done.returncode == 0, done.stderr
    assert "100 TCU_Pressure answers" in done.stderr
    assert supervisor.stop(tcu) == 0


def test_no_child_left_behind(supervisor):
    """The fixtures' Supervisor kills what it started (sanity check of the helper itself)."""
    child = supervisor.start(
        "sleeper",
        [
            sys.executable,
            "-c",
            "import time; from rig.status import report_ready; report_ready(); time.sleep(60)",
        ],
    )
    pid = child.pid
    supervisor.stop_all()
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)
