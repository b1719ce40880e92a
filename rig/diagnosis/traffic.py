"""Experiment traffic without a bus: the frames a ``rig log`` of ``rig excite`` -> ``rig tcu``
would record, made in-process from the same code.

The commands are encoded as :class:`rig.excite.Exciter` encodes them, the TCU is a
:class:`rig.tcu.core.TcuCore` (with its fault injector) stepped as
:class:`rig.tcu.runner.TcuRunner` steps it (the plant settled at the first command), and the
frames are timestamped on the 10 ms grid, each answer 1 ms after its command. In lockstep a
step runs the command of its tick and ``TCU_Pressure`` carries that ``Cmd_Tick``; in
realtime (a TCU whose clock and the host's run in phase, without jitter) a step runs the
latest command and the tick is the TCU's own step count, so the frames a fault holds back
arrive late, as over the bus. Long healthy runs for the false-alarm rate are made this way;
the agreement with the bus path on a lockstep sample is checked by
``benchmarks/diagnosis.py``.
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


def experiment_frames(
    profile,
    faults: Iterable[FaultSpec] = (),
    oil_temp_c: float = 40.0,
    seed: int | None = None,
    params=None,
    codec: Codec | None = None,
    clock: Clock = Clock.LOCKSTEP,
) -> tuple[list[can.Message], list[dict]]:
    """Every frame of one experiment of ``profile`` on a TCU with ``clock``, and the faults'
    ground truth.

    Returns ``(frames, records)``: the commands and the TCU's frames in bus order, and
    :attr:`FaultInjector.records` (onset steps and ticks).
    """
    codec = codec or Codec()
    plant = Plant(params, oil_temp_c=oil_temp_c, seed=seed)
    injector = FaultInjector(plant, codec, seed=seed)
    for spec in faults:
        injector.schedule(spec)
    core = TcuCore(plant, TcuConfig(clock=clock, oil_temp_c=oil_temp_c), codec, injector)
    lockstep = clock == Clock.LOCKSTEP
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
        step = core.step(command, step_tick=command.tick if lockstep else None)
        for frame in step.frames:
            frame.timestamp = now + ANSWER_AFTER_S
            frames.append(frame)
    return frames, injector.records
