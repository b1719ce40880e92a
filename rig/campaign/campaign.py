"""A campaign: every preset run on the bus as an experiment, one log per experiment.

For each preset, :func:`run_experiment` starts ``rig log`` (writing the log and
its sidecar metadata) and ``rig tcu`` as separate processes, sends the profile
with :class:`rig.excite.Exciter` from this process, stops both and checks the log:
in lockstep every command must have exactly one answer with contiguous ticks.
:func:`run_campaign` brings the bus up when nothing is configured and tears down
whatever it started, on every exit path.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from rig.bus import add_bus_arguments, describe_bus, open_bus, resolve_bus_config
from rig.bus.service import bus_down, bus_up, describe_record
from rig.campaign import CAMPAIGN_PRESETS
from rig.campaign.supervisor import Supervisor
from rig.codec import Codec
from rig.errors import BusError, ConfigError, E2EError, ExperimentError
from rig.excite import DEFAULT_WINDOW, Exciter, ExciteResult
from rig.logio import read_frames
from rig.plant import load_params
from rig.profiles import PRESETS, build_profile
from rig.tcu.core import COMMAND, PRESSURE, signal_modulus

#: Time for the last frames to reach the logger before it is stopped (s).
SETTLE_S = 0.3


@dataclass
class CampaignConfig:
    """What a campaign runs and where it writes."""

    out_dir: Path
    clock: str = "lockstep"
    presets: Sequence[str] = CAMPAIGN_PRESETS
    suffix: str = ".log"
    #: python-can flags handed to every child (``-i rig_hub -c 127.0.0.1:PORT``); empty: the default bus.
    bus_args: Sequence[str] = ()
    plant_params: str | None = None
    oil_temp_c: float = 40.0
    #: Experiment ``i`` runs its TCU with ``seed + i``; ``None``: unseeded noise.
    seed: int | None = 0
    noise: bool = True
    #: Further ``rig tcu`` options (failsafe duties, timeout).
    tcu_args: Sequence[str] = ()
    answer_timeout_s: float = 1.0
    window: int = DEFAULT_WINDOW
    progress: bool | None = None
    #: Preset name -> duration (s) overriding the preset's own (short smoke runs).
    durations: Mapping[str, float] = field(default_factory=dict)


@dataclass
class ExperimentRecord:
    preset: str
    log_path: Path
    result: ExciteResult
    frames_logged: int
    tcu_summary: list[str] = field(default_factory=list)


def tcu_argv(config: CampaignConfig, seed: int | None) -> list[str]:
    argv = ["tcu", *config.bus_args, "--clock", config.clock, "--oil-temp", str(config.oil_temp_c)]
    if config.plant_params:
        argv += ["--plant-params", str(config.plant_params)]
    if seed is not None:
        argv += ["--seed", str(seed)]
    if not config.noise:
        argv.append("--no-noise")
    return argv + list(config.tcu_args)


def experiment_meta(config: CampaignConfig, profile, seed: int | None, index: int) -> dict:
    """The sidecar metadata of one experiment (the logger adds bus and DBC hash)."""
    params = load_params(config.plant_params)
    return {
        "experiment": {
            "preset": profile.name,
            "index": index,
            "clock": config.clock,
            "steps": len(profile.t),
            "profile": profile.meta,
        },
        "tcu": {
            "seed": seed,
            "oil_temp_c": config.oil_temp_c,
            "noise": config.noise,
            "plant_params_file": str(config.plant_params) if config.plant_params else None,
            "options": list(config.tcu_args),
        },
        "plant": params.as_dict(),
    }


def check_log(path: Path, result: ExciteResult, clock: str, codec: Codec) -> int:
    """Check the recorded log against what was sent; returns the number of frames in it.

    Lockstep: one ``HIL_DutyCmd`` and exactly one ``TCU_Pressure`` per step, ticks contiguous.
    Realtime: every command recorded.
    """
    command_id, pressure_id = codec.frame_id(COMMAND), codec.frame_id(PRESSURE)
    commands: list[int] = []
    answers: list[int] = []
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
            commands.append(int(frame.signals["Cmd_Tick"]))
        else:
            answers.append(int(frame.signals["Step_Tick"]))
    modulus = signal_modulus(codec, COMMAND, "Cmd_Tick")
    expected = [k % modulus for k in range(result.steps)]
    if commands != expected:
        raise ExperimentError(
            f"{path}: recorded {len(commands)} {COMMAND} frames for {result.steps} steps sent"
            + ("" if len(commands) != result.steps else " (ticks out of order)")
        )
    if clock == "lockstep" and answers != expected:
        raise ExperimentError(
            f"{path}: recorded {len(answers)} {PRESSURE} answers for {result.steps} steps"
            + ("" if len(answers) != result.steps else " (ticks not contiguous)")
        )
    return frames


def frame_name(msg, codec: Codec) -> str:
    return COMMAND if msg.arbitration_id == codec.frame_id(COMMAND) else PRESSURE


def run_experiment(
    supervisor: Supervisor,
    exciter: Exciter,
    preset: str,
    index: int,
    config: CampaignConfig,
) -> ExperimentRecord:
    """Run one preset: logger and TCU up, profile sent, both stopped, log checked."""
    profile = build_profile(preset, duration=config.durations.get(preset))
    seed = None if config.seed is None else config.seed + index
    log_path = Path(config.out_dir) / f"{preset}{config.suffix}"
    meta = experiment_meta(config, profile, seed, index)
    exciter.drain()  # nothing left over from the previous experiment
    # both start in parallel; a ready line comes once the process is on the bus and receiving
    logger = supervisor.start_rig(
        f"rig log ({preset})",
        ["log", *config.bus_args, "-o", str(log_path), "--meta", json.dumps(meta)],
        wait=False,
    )
    tcu = supervisor.start_rig(f"rig tcu ({preset})", tcu_argv(config, seed), wait=False)
    supervisor.wait_ready(logger)
    supervisor.wait_ready(tcu)
    try:
        result = exciter.run(
            profile,
            clock=config.clock,
            timeout_s=config.answer_timeout_s,
            window=config.window,
            progress=config.progress,
        )
    except ExperimentError as exc:
        supervisor.check_alive()  # a dead TCU or logger is the better explanation
        supervisor.stop(tcu)
        said = [
            line.removeprefix("rig tcu: ")
            for line in tcu.output()
            if line.startswith("rig tcu: commands")
        ]
        raise ExperimentError(
            f"{exc} (rig tcu: {said[-1] if said else tcu.last_words()})"
        ) from None
    supervisor.check_alive()
    tcu_code = supervisor.stop(tcu)
    tcu_summary = [line for line in tcu.output() if line.startswith("rig tcu:")]
    if tcu_code != 0:
        raise ExperimentError(f"{tcu.name} exited with code {tcu_code}: {tcu.last_words()}")
    time.sleep(SETTLE_S)
    log_code = supervisor.stop(logger)
    if log_code != 0:
        raise ExperimentError(f"{logger.name} exited with code {log_code}: {logger.last_words()}")
    frames = check_log(log_path, result, config.clock, exciter.codec)
    return ExperimentRecord(preset, log_path, result, frames, tcu_summary)


def run_campaign(
    config: CampaignConfig,
    report: Callable[[str], None] = lambda line: print(line, file=sys.stderr, flush=True),
) -> list[ExperimentRecord]:
    """Run every preset of ``config``; bring the bus up (and down again) if none is configured."""
    unknown = [name for name in config.presets if name not in PRESETS]
    if unknown:
        raise ExperimentError(
            f"unknown preset(s) {', '.join(unknown)}; known: {', '.join(PRESETS)}"
        )
    out_dir = Path(config.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    started_bus = None
    if not config.bus_args:
        try:
            resolve_bus_config()
        except BusError:
            started_bus = bus_up()
            for note in started_bus.notes:
                report(f"rig campaign: {note}")
            report(f"rig campaign: brought up {describe_record(started_bus.record)}")
    records: list[ExperimentRecord] = []
    try:
        bus = open_bus(namespace_from_bus_args(config.bus_args))
        try:
            report(
                f"rig campaign: {len(config.presets)} experiments on {describe_bus(bus)}, clock {config.clock}"
            )
            exciter = Exciter(bus)
            with Supervisor() as supervisor:
                for index, preset in enumerate(config.presets):
                    report(f"rig campaign: [{index + 1}/{len(config.presets)}] {preset}")
                    try:
                        record = run_experiment(supervisor, exciter, preset, index, config)
                    except ExperimentError as exc:
                        raise ExperimentError(f"experiment {preset}: {exc}") from None
                    records.append(record)
                    report(
                        f"rig campaign: {record.result}; {record.frames_logged} frames in {record.log_path}"
                    )
        finally:
            bus.shutdown()
    finally:
        if started_bus is not None and not started_bus.already_up:
            report(f"rig campaign: took down {bus_down()}")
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
