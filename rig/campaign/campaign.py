"""A campaign: every preset run on the bus as an experiment, one log per experiment.

For each preset, :func:`run_experiment` starts ``rig log`` (writing the log and
its sidecar metadata) and ``rig tcu`` as separate processes, sends the profile
with :class:`rig.excite.Exciter` from this process, stops both and checks the log:
in lockstep every command must have exactly one answer with contiguous ticks.
:func:`run_campaign` brings up a private bus when nothing is configured
(:mod:`rig.campaign.privatebus`) and tears it down on every exit path. The
children report readiness and results through :mod:`rig.status`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from rig.bus import add_bus_arguments, describe_bus, open_bus
from rig.campaign.faultplan import FaultExperiment
from rig.campaign.privatebus import bus_args_of, private_bus_if_needed
from rig.campaign.supervisor import ChildProcess, Supervisor
from rig.codec import Codec
from rig.errors import ConfigError, E2EError, ExperimentError
from rig.excite import DEFAULT_WINDOW, Exciter, ExciteResult
from rig.faults.injector import steps_of
from rig.faults.spec import BY_NAME, FaultSpec
from rig.logio import read_frames, read_sidecar
from rig.plant import load_params
from rig.profiles import PRESETS, Profile, build_profile
from rig.status import fields_text
from rig.tcu.core import TcuConfig
from rig.vocab import CAMPAIGN_ORDER, COMMAND, PRESSURE, TICK_SIGNALS, Clock, tick_modulus

#: The TCU's bus fault that sends ``TCU_Pressure`` frames twice (a KeyError here if it goes).
REPEAT_FAULT = BY_NAME["repeat"].name
#: Time for the last frames to reach the logger before it is stopped (s).
SETTLE_S = 0.3


@dataclass
class CampaignConfig:
    """What a campaign runs and where it writes."""

    out_dir: Path
    clock: Clock = Clock.LOCKSTEP
    presets: Sequence[str] = CAMPAIGN_ORDER
    suffix: str = ".log"
    #: python-can flags handed to every child (``-i rig_hub -c 127.0.0.1:PORT``); empty: the
    #: configured bus, else a private one started for this campaign.
    bus_args: Sequence[str] = ()
    plant_params: str | None = None
    oil_temp_c: float = TcuConfig.oil_temp_c
    #: Experiment ``i`` runs its TCU with ``seed + i``; ``None``: unseeded noise.
    seed: int | None = 0
    noise: bool = True
    #: The TCU's duties on command timeout (%) and the timeout (ms).
    failsafe_pcsv: float = TcuConfig.failsafe_pcsv
    failsafe_sol: float = TcuConfig.failsafe_sol
    timeout_ms: float = TcuConfig.timeout_s * 1e3
    #: ``rig tcu --rt-priority``: SCHED_FIFO priority (0: normal scheduling).
    rt_priority: int = 0
    answer_timeout_s: float = 1.0
    window: int = DEFAULT_WINDOW
    progress: bool | None = None
    #: Preset name -> duration (s) overriding the preset's own (short smoke runs).
    durations: Mapping[str, float] = field(default_factory=dict)
    #: ``rig campaign --faults``: these experiments (preset and faults) instead of ``presets``.
    fault_plan: Sequence[FaultExperiment] = ()

    def tcu_config(self) -> TcuConfig:
        """The configuration every ``rig tcu`` of this campaign runs with."""
        return TcuConfig(
            clock=Clock(self.clock),
            failsafe_pcsv=self.failsafe_pcsv,
            failsafe_sol=self.failsafe_sol,
            timeout_s=self.timeout_ms / 1e3,
            oil_temp_c=self.oil_temp_c,
        )


@dataclass
class ExperimentRecord:
    preset: str
    log_path: Path
    result: ExciteResult
    frames_logged: int
    #: The TCU's ``result`` report: ``steps``, ``commands`` (counts by outcome), ``summary``.
    tcu_result: dict[str, Any] = field(default_factory=dict)


def tcu_argv(config: CampaignConfig, seed: int | None) -> list[str]:
    """``rig tcu`` with every option of :meth:`CampaignConfig.tcu_config` spelled out."""
    argv = [
        "tcu",
        *config.bus_args,
        "--clock",
        str(config.clock),
        "--oil-temp",
        str(config.oil_temp_c),
        "--failsafe-pcsv",
        str(config.failsafe_pcsv),
        "--failsafe-sol",
        str(config.failsafe_sol),
        "--timeout-ms",
        str(config.timeout_ms),
    ]
    if config.rt_priority:
        argv += ["--rt-priority", str(config.rt_priority)]
    if config.plant_params:
        argv += ["--plant-params", str(config.plant_params)]
    if seed is not None:
        argv += ["--seed", str(seed)]
    if not config.noise:
        argv.append("--no-noise")
    return argv


def experiment_meta(
    config: CampaignConfig,
    profile: Profile,
    seed: int | None,
    index: int,
    faults: Sequence[FaultSpec] = (),
) -> dict[str, Any]:
    """The sidecar metadata of one experiment (the logger adds bus and DBC hash).

    ``tcu.config`` is the TCU's configuration as a document (the fields of
    :class:`rig.tcu.core.TcuConfig`), for readers such as the identifier. ``faults`` is
    the ground truth of the scheduled faults: each spec with its ``onset_step`` (the TCU's
    step count, which in lockstep is the ``Step_Tick`` of the experiment).
    """
    params = load_params(config.plant_params)
    tcu_config = {
        key: value
        for key, value in dataclasses.asdict(config.tcu_config()).items()
        if isinstance(value, (str, int, float, bool, type(None)))
    }
    return {
        "experiment": {
            "preset": profile.name,
            "index": index,
            "clock": str(config.clock),
            "steps": len(profile.t),
            "profile": profile.meta,
        },
        "tcu": {
            "seed": seed,
            "noise": config.noise,
            "plant_params_file": str(config.plant_params) if config.plant_params else None,
            "config": tcu_config,
        },
        "plant": params.as_dict(),
        "faults": [
            {**spec.as_dict(), "code": spec.definition.code, "onset_step": steps_of(spec.onset)}
            for spec in faults
        ],
    }


def check_log(path: Path, result: ExciteResult, clock: str, codec: Codec) -> int:
    """Check the recorded log against what was sent; returns the number of frames in it.

    Lockstep: one ``HIL_DutyCmd`` and exactly one ``TCU_Pressure`` per step, ticks contiguous.
    Realtime: every command recorded. More frames than this campaign sent means that
    another sender shares the bus, and the error says so. When the log's sidecar lists the
    TCU's ``repeat`` bus fault, a ``TCU_Pressure`` frame that is a byte-identical copy of the
    one before it (same tick, same E2E counter and CRC: the TCU sent it twice) counts once;
    answers of a second sender differ from ours and are still refused.
    """
    command_id, pressure_id = codec.frame_id(COMMAND), codec.frame_id(PRESSURE)
    repeats = sends_answers_twice(read_sidecar(path))
    commands: list[int] = []
    answers: list[int] = []
    last_answer: bytes | None = None
    frames = 0
    for msg in read_frames(path):
        frames += 1
        if msg.arbitration_id not in (command_id, pressure_id):
            continue
        try:
            frame = codec.decode(msg)
        except E2EError as exc:
            raise ExperimentError(
                f"{path}: a recorded {frame_name(msg, codec)} frame fails its check: {exc}"
            ) from None
        if msg.arbitration_id == command_id:
            commands.append(int(frame.signals[TICK_SIGNALS[COMMAND]]))
            continue
        data = bytes(msg.data)
        if not (repeats and data == last_answer):
            answers.append(int(frame.signals[TICK_SIGNALS[PRESSURE]]))
        last_answer = data
    modulus = tick_modulus(codec, COMMAND)
    expected = [k % modulus for k in range(result.steps)]
    for name, got, check in (
        (COMMAND, commands, True),
        (PRESSURE, answers, clock == Clock.LOCKSTEP),
    ):
        if not check or got == expected:
            continue
        what = "answers" if name == PRESSURE else "frames"
        if len(got) > result.steps:
            raise ExperimentError(
                f"{path}: recorded {len(got)} {name} {what} for {result.steps} steps sent: "
                f"another sender is on the bus"
            )
        raise ExperimentError(
            f"{path}: recorded {len(got)} {name} {what} for {result.steps} steps"
            + (" sent" if name == COMMAND else "")
            + ("" if len(got) != result.steps else " (ticks out of order)")
        )
    return frames


def sends_answers_twice(meta: Mapping[str, Any]) -> bool:
    """Whether the experiment of sidecar ``meta`` ran its TCU with the ``repeat`` bus fault
    (``TCU_Pressure`` frames sent twice), as :func:`experiment_meta` records it."""
    faults = meta.get("faults")
    return isinstance(faults, list) and any(
        isinstance(fault, dict) and fault.get("kind") == REPEAT_FAULT for fault in faults
    )


def frame_name(msg: can.Message, codec: Codec) -> str:
    return COMMAND if msg.arbitration_id == codec.frame_id(COMMAND) else PRESSURE


def reported_result(child: ChildProcess, *required: str) -> dict[str, Any]:
    """The ``result`` report of a stopped child, holding the ``required`` fields.

    A child that made no such report is an :class:`ExperimentError` naming it.
    """
    result = child.result()
    if result is None:
        raise ExperimentError(
            f"{child.name} stopped without its result report: {child.last_words()}"
        )
    missing = [name for name in required if name not in result]
    if missing:
        raise ExperimentError(f"{child.name}'s result report lacks {', '.join(missing)}")
    return result


def run_experiment(
    supervisor: Supervisor,
    exciter: Exciter,
    preset: str,
    index: int,
    config: CampaignConfig,
    ready: Callable[[dict[str, Any]], None] | None = None,
    faults: Sequence[FaultSpec] = (),
    name: str | None = None,
) -> ExperimentRecord:
    """Run one preset: logger and TCU up, profile sent, both stopped, log checked.

    ``ready``, if given, is called with ``{"preset", "pids"}`` once the logger and
    the TCU have reported ready. ``faults`` are given to the TCU (``--fault``) and
    recorded in the sidecar; ``name`` names the log (default: the preset).
    """
    profile = build_profile(preset, duration=config.durations.get(preset))
    seed = None if config.seed is None else config.seed + index
    log_path = Path(config.out_dir) / f"{name or preset}{config.suffix}"
    meta = experiment_meta(config, profile, seed, index, faults)
    exciter.drain()  # nothing left over from the previous experiment
    # both start in parallel; each reports ready once it is on the bus and receiving.
    # --force: a campaign regenerates its logs on purpose, and rig log keeps the old
    # file until the new recording has ended cleanly
    logger = supervisor.start_rig(
        f"rig log ({preset})",
        ["log", *config.bus_args, "-o", str(log_path), "--force", "--meta", json.dumps(meta)],
        wait=False,
    )
    argv = tcu_argv(config, seed) + [f"--fault={spec}" for spec in faults]
    tcu = supervisor.start_rig(f"rig tcu ({preset})", argv, wait=False)
    supervisor.wait_ready(logger)
    supervisor.wait_ready(tcu)
    if ready is not None:
        ready({"preset": preset, "pids": {logger.name: logger.pid, tcu.name: tcu.pid}})
    try:
        result = exciter.run(
            profile,
            clock=str(config.clock),
            timeout_s=config.answer_timeout_s,
            window=config.window,
            progress=config.progress,
        )
    except ExperimentError as exc:
        supervisor.check_alive()  # a dead TCU or logger is the better explanation
        supervisor.stop(tcu)
        said = (tcu.result() or {}).get("commands")
        reason = fields_text(said) if isinstance(said, dict) else tcu.last_words()
        raise ExperimentError(f"{exc} (rig tcu: commands {reason})") from None
    supervisor.check_alive()
    tcu_code = supervisor.stop(tcu)
    if tcu_code != 0:
        raise ExperimentError(f"{tcu.name} exited with code {tcu_code}: {tcu.last_words()}")
    tcu_result = reported_result(tcu, "steps", "commands")
    time.sleep(SETTLE_S)
    log_code = supervisor.stop(logger)
    if log_code != 0:
        raise ExperimentError(f"{logger.name} exited with code {log_code}: {logger.last_words()}")
    recorded = reported_result(logger, "frames_recorded")["frames_recorded"]
    frames = check_log(log_path, result, str(config.clock), exciter.codec)
    if recorded != frames:
        raise ExperimentError(
            f"{log_path}: {logger.name} reported {recorded} frames recorded, "
            f"the file holds {frames}"
        )
    return ExperimentRecord(preset, log_path, result, frames, tcu_result)


def run_campaign(
    config: CampaignConfig,
    report: Callable[[str], None] = lambda line: print(line, file=sys.stderr, flush=True),
    ready: Callable[[dict[str, Any]], None] | None = None,
) -> list[ExperimentRecord]:
    """Run every preset of ``config``.

    Without ``config.bus_args`` the campaign uses the configured bus, or, if none
    is, brings up a private one for itself and its children and takes it down
    again on every exit path; it never touches a bus it did not start.
    ``ready`` is called once, when the first experiment's logger and TCU are ready.
    """
    plan = list(config.fault_plan) or [FaultExperiment(preset, ()) for preset in config.presets]
    unknown = [name for name in config.presets if name not in PRESETS]
    if unknown and not config.fault_plan:
        raise ExperimentError(
            f"unknown preset(s) {', '.join(unknown)}; known: {', '.join(PRESETS)}"
        )
    out_dir = Path(config.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    records: list[ExperimentRecord] = []
    with private_bus_if_needed(config.bus_args, lambda line: report(f"rig campaign: {line}")) as up:
        if up is not None:
            config = dataclasses.replace(config, bus_args=bus_args_of(up))
        bus = open_bus(namespace_from_bus_args(config.bus_args))
        try:
            report(
                f"rig campaign: {len(plan)} experiments on {describe_bus(bus)}, "
                f"clock {config.clock}"
            )
            exciter = Exciter(bus)
            with Supervisor() as supervisor:
                for index, experiment in enumerate(plan):
                    preset = experiment.preset
                    name = f"{index:03d}-{experiment.name}" if config.fault_plan else preset
                    report(f"rig campaign: [{index + 1}/{len(plan)}] {name}")
                    try:
                        record = run_experiment(
                            supervisor,
                            exciter,
                            preset,
                            index,
                            config,
                            ready if index == 0 else None,
                            experiment.faults,
                            name,
                        )
                    except ExperimentError as exc:
                        raise ExperimentError(f"experiment {name}: {exc}") from None
                    records.append(record)
                    report(
                        f"rig campaign: {record.result}; {record.frames_logged} frames in "
                        f"{record.log_path}"
                    )
        finally:
            bus.shutdown()
    return records


def bus_args_from_namespace(args: argparse.Namespace) -> list[str]:
    """The python-can flags of ``args`` as command-line words, to hand to child processes."""
    argv: list[str] = []
    for key, flag in (
        ("interface", "-i"),
        ("channel", "-c"),
        ("bitrate", "-b"),
        ("data_bitrate", "--data-bitrate"),
    ):
        if getattr(args, key, None) is not None:
            argv += [flag, str(getattr(args, key))]
    if getattr(args, "fd", False):
        argv.append("--fd")
    if getattr(args, "timing", None) is not None:
        raise ConfigError(
            "--timing cannot be handed on to the campaign's processes; use -b/--bus-kwargs"
        )
    kwargs = getattr(args, "bus_kwargs", None) or {}
    if kwargs:
        argv += ["--bus-kwargs", *(f"{key}={value}" for key, value in kwargs.items())]
    return argv


def namespace_from_bus_args(bus_args: Sequence[str]) -> argparse.Namespace:
    """Parse python-can flags back into a namespace for :func:`rig.bus.open_bus`."""
    parser = argparse.ArgumentParser(prog="rig campaign", add_help=False)
    add_bus_arguments(parser)
    return parser.parse_args(list(bus_args))
