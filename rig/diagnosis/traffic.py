"""Lockstep traffic without a bus: the frames a ``rig log`` of ``rig excite`` -> ``rig tcu
--clock lockstep`` would record, made in-process from the same code.

The commands are encoded as :class:`rig.excite.Exciter` encodes them, the TCU is a
:class:`rig.tcu.core.TcuCore` (with its fault injector) stepped exactly as
:class:`rig.tcu.runner.TcuRunner` steps it in lockstep (the plant settled at the first
command), and the frames are timestamped on the 10 ms grid, each answer 1 ms after its
command. Long healthy runs for the false-alarm rate are made this way; the agreement
with the bus path on a sample is checked by ``benchmarks/diagnosis.py``.
"""

from __future__ import annotations

from collections.abc import Iterable

import can

from rig.codec import Codec
from rig.faults.injector import FaultInjector
from rig.faults.spec import FaultSpec
from rig.plant import Plant
from rig.tcu.core import TcuConfig, TcuCore
from rig.vocab import COMMAND, STEP_S, TICK_SIGNALS, Clock, tick_modulus

#: Answer time after its command in the made-up timestamps (s).
ANSWER_AFTER_S = 0.001


def lockstep_frames(
    profile,
    faults: Iterable[FaultSpec] = (),
    oil_temp_c: float = 40.0,
    seed: int | None = None,
    params=None,
    codec: Codec | None = None,
) -> tuple[list[can.Message], list[dict]]:
    """Every frame of one lockstep experiment of ``profile`` and the faults' ground truth.

    Returns ``(frames, records)``: the commands and the TCU's frames in bus order, and
    :attr:`FaultInjector.records` (onset steps and ticks).
    """
    codec = codec or Codec()
    plant = Plant(params, oil_temp_c=oil_temp_c, seed=seed)
    injector = FaultInjector(plant, codec, seed=seed)
    for spec in faults:
        injector.schedule(spec)
    core = TcuCore(plant, TcuConfig(clock=Clock.LOCKSTEP, oil_temp_c=oil_temp_c), codec, injector)
    modulus = tick_modulus(codec, COMMAND)
    frames: list[can.Message] = []
    for status in core.status_frames(0.0, 0):  # rig tcu announces itself
        status.timestamp = 0.0
        frames.append(status)
    for k, (pcsv, sol) in enumerate(zip(profile.pcsv_duty, profile.sol_duty, strict=True)):
        now = (k + 1) * STEP_S
        msg = codec.encode(
            COMMAND,
            {"PCSV_Duty": float(pcsv), "SOL_Duty": float(sol), TICK_SIGNALS[COMMAND]: k % modulus},
        )
        msg.timestamp = now
        frames.append(msg)
        command = core.receive(msg, now)
        if command is None:
            continue
        if core.steps == 0:
            plant.reset(command.pcsv_duty, command.sol_duty)
        for frame in core.step(command, step_tick=command.tick).frames:
            frame.timestamp = now + ANSWER_AFTER_S
            frames.append(frame)
    return frames, injector.records
