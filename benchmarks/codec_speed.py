"""Cost of one codec encode and decode (E2E profile 2 protected) beside plain cantools.

Usage: .venv/bin/python benchmarks/codec_speed.py [--repeat N]
Prints microseconds per call, best of 5 runs, for TCU_Pressure and HIL_DutyCmd.
"""

from __future__ import annotations

import argparse
import timeit

import can
import cantools
from cantools.autosar import compute_profile2_crc

import rig
from rig.codec import Codec

SIGNALS = {
    "TCU_Pressure": {
        "Cmd_Timeout": 0,
        "Failsafe_Active": 0,
        "Cmd_Rejected": 0,
        "P_Eff": 5.123,
        "P_Line": 7.2,
        "Step_Tick": 123,
    },
    "HIL_DutyCmd": {"PCSV_Duty": 12.34, "SOL_Duty": 100.0, "Cmd_Tick": 123},
}


def best_us(func, repeat: int) -> float:
    return min(timeit.repeat(func, number=repeat, repeat=5)) / repeat * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=20000, help="calls per run (default 20000)")
    n = parser.parse_args().repeat
    codec = Codec()
    plain = cantools.database.load_file(str(rig.DBC_PATH))
    print(
        f"{'message':14s} {'rig encode':>11s} {'rig decode':>11s} {'rig both':>9s} "
        f"{'cantools enc':>13s} {'cantools dec':>13s} {'E2E CRC':>8s}   (microseconds per call)"
    )
    for name, signals in SIGNALS.items():
        msg = codec.encode(name, signals)
        message = plain.get_message_by_name(name)
        full = {**signals, f"{name}_CRC": 0, f"{name}_Counter": 0}
        data = bytes(msg.data)
        encode = best_us(lambda: codec.encode(name, signals), n)
        decode = best_us(lambda: codec.decode(msg), n)
        plain_encode = best_us(
            lambda: can.Message(
                arbitration_id=message.frame_id, data=message.encode(full), is_extended_id=False
            ),
            n,
        )
        plain_decode = best_us(lambda: message.decode(data, decode_choices=False), n)
        crc = best_us(lambda: compute_profile2_crc(data, 0x20), n)
        print(
            f"{name:14s} {encode:11.1f} {decode:11.1f} {encode + decode:9.1f} "
            f"{plain_encode:13.1f} {plain_decode:13.1f} {crc:8.1f}"
        )


if __name__ == "__main__":
    main()
