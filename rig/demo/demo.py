"""The main job: every stage of the rig, in order, each as separate processes on the bus."""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from rig.bus import describe_bus, open_bus, resolve_bus_config
from rig.bus.service import bus_down, bus_up, describe_record
from rig.campaign import (
    CampaignConfig,
    ExperimentRecord,
    Supervisor,
    namespace_from_bus_args,
    run_campaign,
)
from rig.demo.live import LiveObserverRun, read_live_run
from rig.errors import BusError, ExperimentError, RigError
from rig.ident.dataset import read_log
from rig.ident.pipeline import Identified, default_config, evaluate, identify, save

log = logging.getLogger("rig.demo")

STAGES = (
    "bus",
    "identification experiments",
    "identification",
    "observer",
    "validation experiments",
    "evaluation",
    "report",
)
ID_PRESETS = ("mpc-id", "apc-id", "combined-id")
VALIDATION_PRESETS = ("mpc-slow", "mpc-step", "apc-slow", "apc-step", "combined")
#: ``--quick``: shorter experiments and one small network per model, for a smoke run.
QUICK_DURATIONS = {
    "mpc-id": 40.0,
    "apc-id": 40.0,
    "combined-id": 40.0,
    "mpc-slow": 8.0,
    "mpc-step": 8.0,
    "apc-slow": 8.0,
    "apc-step": 8.0,
    "combined": 10.0,
}
QUICK_TRAINING = {
    "hidden": (6,),
    "restarts": 1,
    "max_iter": 10,
    "sim_max_iter": 20,
    "horizons": (50, 200, 1000),
}
#: The coupled part keeps its own short one-step stage (see rig.ident.pipeline.COUPLED).
QUICK_TRAINING_COUPLED = {**QUICK_TRAINING, "max_iter": 3}
#: ``--clock realtime``: the TCU and the sender run under SCHED_FIFO at this priority where
#: allowed (root or CAP_SYS_NICE), so a busy machine does not push the TCU into failsafe.
REALTIME_PRIORITY = 50
#: Longest wait for the observer's ready line (s): it loads torch and the models.
OBSERVER_READY_S = 60.0


@dataclass
class DemoConfig:
    out_dir: Path = Path("out")
    clock: str = "lockstep"
    quick: bool = False
    #: python-can flags for every process; empty: vcan0 where possible, else the loopback hub.
    bus_args: Sequence[str] = ()
    seed: int = 0
    progress: bool | None = None


@dataclass
class DemoResult:
    bus: str = ""
    bus_note: str = ""
    clock: str = ""
    stage_seconds: dict[str, float] = field(default_factory=dict)
    experiments: list[ExperimentRecord] = field(default_factory=list)
    identified: Identified | None = None
    live: list[LiveObserverRun] = field(default_factory=list)
    observer_summary: str = ""
    report: Path | None = None


class Stage:
    """Times one stage and names it in any error raised inside it."""

    def __init__(self, name: str, result: DemoResult, say: Callable[[str], None]) -> None:
        self.name, self.result, self.say = name, result, say

    def __enter__(self) -> Stage:
        self.say(f"[{STAGES.index(self.name) + 1}/{len(STAGES)}] {self.name}")
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        seconds = time.perf_counter() - self.t0
        self.result.stage_seconds[self.name] = seconds
        if exc is None:
            self.say(f"      {self.name}: done in {seconds:.1f} s")
        elif (isinstance(exc, RigError) and not isinstance(exc, ExperimentError)) or (isinstance(exc, ExperimentError) and not str(exc).startswith("stage '")):
            raise ExperimentError(f"stage '{self.name}' failed: {exc}") from None
        return False


@contextlib.contextmanager
def realtime_sender(clock: str, say: Callable[[str], None]) -> Iterator[None]:
    """Realtime experiments: the sender (this thread) under SCHED_FIFO while they run, where allowed."""
    if clock != "realtime":
        yield
        return
    from rig.tcu.clock import use_realtime_priority

    problem = use_realtime_priority(REALTIME_PRIORITY)
    if problem is not None:
        say(f"      realtime: {problem}; the sender runs with normal scheduling")
    try:
        yield
    finally:
        if problem is None:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def _say(line: str) -> None:
    print(f"rig demo: {line}", file=sys.stderr, flush=True)


def run_demo(config: DemoConfig, say: Callable[[str], None] = _say) -> DemoResult:
    """Run every stage; raises :class:`ExperimentError` naming the stage that failed."""
    from rig.demo.report import write_demo_report

    out = Path(config.out_dir)
    logs_dir, models_dir = out / "logs", out / "models"
    result = DemoResult(clock=config.clock)
    durations = QUICK_DURATIONS if config.quick else {}
    started_bus = None
    tcu_args = ["--rt-priority", str(REALTIME_PRIORITY)] if config.clock == "realtime" else []

    def campaign(presets: Sequence[str]) -> list[ExperimentRecord]:
        with realtime_sender(config.clock, say):
            return run_campaign(
                CampaignConfig(
                    out_dir=logs_dir,
                    clock=config.clock,
                    presets=presets,
                    bus_args=config.bus_args,
                    seed=config.seed + (0 if presets[0] in ID_PRESETS else len(ID_PRESETS)),
                    progress=config.progress,
                    durations=durations,
                    tcu_args=tcu_args,
                ),
                report=lambda line: say("      " + line.removeprefix("rig campaign: ")),
            )

    try:
        with Stage("bus", result, say):
            if not config.bus_args:
                try:
                    resolve_bus_config()
                    result.bus_note = "the bus already configured"
                except BusError:
                    started_bus = bus_up()
                    result.bus_note = "; ".join(started_bus.notes) or "brought up by rig demo"
                    say(f"      brought up {describe_record(started_bus.record)}")
            bus = open_bus(namespace_from_bus_args(config.bus_args))
            result.bus = describe_bus(bus)
            bus.shutdown()
            say(f"      bus: {result.bus} ({result.bus_note or 'given on the command line'})")

        with Stage("identification experiments", result, say):
            result.experiments += campaign(ID_PRESETS)

        with Stage("identification", result, say):
            records = [read_log(rec.log_path) for rec in result.experiments]
            quick = {
                "mpc": QUICK_TRAINING,
                "apc": QUICK_TRAINING,
                "combined": QUICK_TRAINING_COUPLED,
            }
            configs = {
                kind: default_config(
                    kind,
                    seed=config.seed,
                    progress=config.progress is not False,
                    **(quick[kind] if config.quick else {}),
                )
                for kind in quick
            }
            identified = identify(records, configs)
            for path in save(identified, models_dir):
                say(f"      wrote {path}")
            result.identified = identified

        with Supervisor(ready_timeout=OBSERVER_READY_S) as supervisor:
            with Stage("observer", result, say):
                observer = supervisor.start_rig(
                    "rig observe",
                    ["observe", *config.bus_args, "--models", str(models_dir)],
                    ready=r"observing on",
                )
                say(f"      rig observe running (pid {observer.pid}) with {models_dir}")
            with Stage("validation experiments", result, say):
                validation = campaign(VALIDATION_PRESETS)
                supervisor.check_alive()
                result.experiments += validation
            code = supervisor.stop(observer)
            result.observer_summary = next(
                (
                    line.split("stopped: ", 1)[1]
                    for line in reversed(observer.output())
                    if "stopped: " in line
                ),
                "",
            )
            if code != 0:
                raise ExperimentError(
                    f"stage 'validation experiments' failed: rig observe exited with code "
                    f"{code}: {observer.last_words()}"
                )

        with Stage("evaluation", result, say):
            identified.records += [read_log(rec.log_path) for rec in validation]
            identified.metrics.clear()
            identified.predictions.clear()
            evaluate(identified)
            result.live = [read_live_run(rec.log_path) for rec in validation]
            silent = [run.name for run in result.live if run.answered == 0]
            if silent:
                raise ExperimentError(
                    f"the live observer published nothing during {', '.join(silent)}"
                )

        with Stage("report", result, say):
            result.report = write_demo_report(result, out)
            say(f"      wrote {result.report} and {out / 'metrics.json'}")
    finally:
        if started_bus is not None and not started_bus.already_up:
            say(f"took down {bus_down()}")
    return result
