"""Cost of one E2E-protected frame: the rig's codec beside cantools plus cantools.autosar.

Usage: .venv/bin/python benchmarks/codec_speed.py [--repeat N]

Prints microseconds per frame, best of 5 runs, for every message of the matrix:
``rig encode`` (range checks, pack, counter, CRC, ``can.Message``) and ``rig decode``
(DLC and CRC check, unpack, range checks, ``Frame``), beside the same work done by
``cantools`` (``Message.encode``/``decode``) with
:func:`cantools.autosar.compute_profile2_crc`, measured in the same run. Bar: encode
and decode each <= 5 us per frame. Last, the observer's ``OBS_Fault`` from its
:class:`rig.codec.FrameTemplate`, no fault (only ``Step_Tick`` packed per frame) and an
alarm (confidence, time since onset and tick packed), each beside ``Codec.encode`` of the
same signals, in the same run.
"""

from __future__ import annotations

import argparse
import timeit

import can
import cantools
from cantools.autosar import compute_profile2_crc

import rig
from rig.codec import Codec

BAR_US = 5.0
#: A representative value for every payload signal of every message.
SIGNALS = {
    "HIL_DutyCmd": {"PCSV_Duty": 12.34, "SOL_Duty": 100.0, "Cmd_Tick": 123},
    "TCU_Pressure": {
        "Cmd_Timeout": 0,
        "Failsafe_Active": 0,
        "Cmd_Rejected": 0,
        "P_Eff": 5.123,
        "P_Line": 7.2,
        "Step_Tick": 123,
    },
    "TCU_Status": {
        "Clock_Mode": 1,
        "Plant_Time": 12.3,
        "Oil_Temp": 40,
        "Jitter_P99": 0.2,
        "Step_Overruns": 0,
    },
    "TCU_CmdStats": {"Cmd_Accepted": 1230, "Rej_CRC": 0, "Rej_Counter": 1, "Rej_DLC": 0},
    "OBS_Pressure": {"Pred_Valid": 1, "Sim_Valid": 1, "P_Eff_Pred": 5.1, "P_Eff_Sim": 5.0},
    "OBS_Status": {"Frames_Processed": 1000, "Latency_P50": 0.1, "Latency_P99": 0.4},
    "OBS_Fault": {
        "Fault_Detected": 0,
        "Fault_Class": 0,
        "Fault_Confidence": 0.0,
        "Time_Since_Onset": 0.0,
        "Step_Tick": 123,
    },
}


def best_us(func, repeat: int) -> float:
    return min(timeit.repeat(func, number=repeat, repeat=5)) / repeat * 1e6


def measure(codec: Codec, message, signals: dict, n: int) -> tuple[float, float, float, float]:
    """``(rig encode, rig decode, cantools encode, cantools decode)`` in us per frame."""
    name = message.name
    msg = codec.encode(name, signals)
    data_ids = codec.data_ids(name)
    full = {s.name: 0 for s in message.signals} | signals
    data = bytes(msg.data)

    def cantools_encode() -> can.Message:
        payload = bytearray(message.encode(full, strict=False))
        payload[0] = compute_profile2_crc(payload, data_ids[payload[1] & 0x0F])
        return can.Message(arbitration_id=message.frame_id, data=payload, is_extended_id=False)

    def cantools_decode() -> dict:
        if compute_profile2_crc(data, data_ids[data[1] & 0x0F]) != data[0]:
            raise ValueError("crc")
        return message.decode(data, decode_choices=False)

    return (
        best_us(lambda: codec.encode(name, signals), n),
        best_us(lambda: codec.decode(msg), n),
        best_us(cantools_encode, n),
        best_us(cantools_decode, n),
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=20000, help="calls per run (default 20000)")
    n = parser.parse_args().repeat
    codec = Codec()
    plain = cantools.database.load_file(str(rig.DBC_PATH))
    print(
        f"{'message':14s} {'rig encode':>11s} {'rig decode':>11s} "
        f"{'cantools enc':>13s} {'cantools dec':>13s}   (us per frame, with E2E; bar {BAR_US:g} us)"
    )
    worst = 0.0
    for name in codec.message_names:
        encode, decode, plain_encode, plain_decode = measure(
            codec, plain.get_message_by_name(name), SIGNALS.get(name, {}), n
        )
        worst = max(worst, encode, decode)
        print(f"{name:14s} {encode:11.1f} {decode:11.1f} {plain_encode:13.1f} {plain_decode:13.1f}")
    print(f"worst rig frame {worst:.1f} us: {'ok' if worst <= BAR_US else 'ABOVE BAR'}")
    no_fault = {k: v for k, v in SIGNALS["OBS_Fault"].items() if k != "Step_Tick"}
    template = codec.template("OBS_Fault", no_fault, "Step_Tick")
    full = best_us(lambda: codec.encode("OBS_Fault", {**no_fault, "Step_Tick": 123}), n)
    templated = best_us(lambda: template.encode(123), n)
    print(f"OBS_Fault, no fault: encode {full:.1f} us, template {templated:.1f} us")
    alarm = {"Fault_Detected": 1, "Fault_Class": 2}
    varying = ("Fault_Confidence", "Time_Since_Onset", "Step_Tick")
    values = (73.6, 1.23, 123)
    template = codec.template("OBS_Fault", alarm, varying)
    full = best_us(
        lambda: codec.encode("OBS_Fault", {**alarm, **dict(zip(varying, values, strict=True))}), n
    )
    templated = best_us(lambda: template.encode(*values), n)
    print(f"OBS_Fault, alarm:    encode {full:.1f} us, template {templated:.1f} us")


if __name__ == "__main__":
    main()
