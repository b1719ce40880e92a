"""The main job: every stage of the rig, in order, each as separate processes on the bus."""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

from rig.bus import describe_bus, open_bus
from rig.campaign import (
    CampaignConfig,
    ExperimentRecord,
    Supervisor,
    namespace_from_bus_args,
    run_campaign,
)
from rig.campaign.privatebus import bus_args_of, private_bus_if_needed
from rig.demo.live import read_live_run
from rig.demo.report import write_demo_report
from rig.demo.result import DemoConfig, DemoResult
from rig.errors import ExperimentError, RigError, StageError
from rig.ident.dataset import read_log
from rig.ident.pipeline import default_config, evaluate, identify, save
from rig.profiles.presets import TRAINING_PRESETS
from rig.status import fields_text
from rig.vocab import CAMPAIGN_ORDER, Clock, ModelKind, PresetName

log = logging.getLogger("rig.demo")

STAGES = (
    "bus",
    "identification experiments",
    "identification",
    "observer",
    "validation experiments",
    "evaluation",
    "diagnosis",
    "generalization suite",
    "control",
    "report",
)
#: The training sets (the paper's, combined-id and the APRBS envelope sets), recorded first.
ID_PRESETS = TRAINING_PRESETS
#: The paper's validations 1-5, recorded with the observer live.
VALIDATION_PRESETS = tuple(p for p in CAMPAIGN_ORDER if p not in ID_PRESETS)
#: ``--quick``: shorter experiments and one small network per model, for a smoke run.
QUICK_DURATIONS = {
    **{PresetName(name): 40.0 for name in TRAINING_PRESETS},
    PresetName.MPC_SLOW: 8.0,
    PresetName.MPC_STEP: 8.0,
    PresetName.APC_SLOW: 8.0,
    PresetName.APC_STEP: 8.0,
    PresetName.COMBINED: 10.0,
}
#: ``--quick`` training: one start per network and short free-run stages (the recipe's own
#: short one-step stage).
QUICK_TRAINING: dict[str, Any] = {
    "hidden": (6,),
    "restarts": 1,
    "sim_max_iter": 20,
    "horizons": (50, 200, 1000),
}
#: ``--clock realtime``: the TCU and the sender run under SCHED_FIFO at this priority where
#: allowed (root or CAP_SYS_NICE), so a busy machine does not push the TCU into failsafe.
REALTIME_PRIORITY = 50
#: Longest wait for the observer's ready report (s): it loads and compiles the models.
OBSERVER_READY_S = 60.0
#: ``--quick``: the generalization suite on the shipped unit and one drawn unit, 8 s each.
QUICK_SUITE = {"units": 2, "duration": 8.0}
#: ``--quick``: the control stage on the up-shift only.
QUICK_CONTROL_PRESETS = ("upshift",)


class Stage:
    """Times one stage and names it in any error raised inside it (as :class:`StageError`)."""

    def __init__(self, name: str, result: DemoResult, say: Callable[[str], None]) -> None:
        self.name, self.result, self.say = name, result, say

    def __enter__(self) -> Stage:
        self.say(f"[{STAGES.index(self.name) + 1}/{len(STAGES)}] {self.name}")
        self.t0 = time.perf_counter()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        seconds = time.perf_counter() - self.t0
        self.result.stage_seconds[self.name] = seconds
        if exc is None:
            self.say(f"      {self.name}: done in {seconds:.1f} s")
        elif isinstance(exc, RigError) and not isinstance(exc, StageError):
            raise StageError(self.name, str(exc)) from None


@contextlib.contextmanager
def realtime_sender(clock: Clock, say: Callable[[str], None]) -> Iterator[None]:
    """Realtime: the sender (this thread) under SCHED_FIFO while experiments run, where allowed."""
    if clock != Clock.REALTIME:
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


def run_demo(
    config: DemoConfig,
    say: Callable[[str], None] = _say,
    ready: Callable[[dict[str, Any]], None] | None = None,
) -> DemoResult:
    """Run every stage; raises :class:`StageError` naming the stage that failed.

    ``ready`` is called once, when the first experiment's logger and TCU are ready.
    """
    out = Path(config.out_dir)
    logs_dir, models_dir = out / "logs", out / "models"
    result = DemoResult(clock=config.clock)
    durations = QUICK_DURATIONS if config.quick else {}
    bus_args = list(config.bus_args)

    def campaign(presets: Sequence[str]) -> list[ExperimentRecord]:
        with realtime_sender(config.clock, say):
            return run_campaign(
                CampaignConfig(
                    out_dir=logs_dir,
                    clock=config.clock,
                    presets=presets,
                    bus_args=bus_args,
                    seed=config.seed + (0 if presets[0] in ID_PRESETS else len(ID_PRESETS)),
                    progress=config.progress,
                    durations=durations,
                    rt_priority=REALTIME_PRIORITY if config.clock == Clock.REALTIME else 0,
                ),
                report=lambda line: say("      " + line.removeprefix("rig campaign: ")),
                ready=ready if presets[0] in ID_PRESETS else None,
            )

    with contextlib.ExitStack() as private:
        with Stage("bus", result, say):
            up = private.enter_context(
                private_bus_if_needed(bus_args, lambda line: say(f"      {line}"))
            )
            if up is not None:
                bus_args = bus_args_of(up)
                result.bus_note = "; ".join(up.notes) or "a private bus brought up by rig demo"
            elif not config.bus_args:
                result.bus_note = "the bus already configured"
            bus = open_bus(namespace_from_bus_args(bus_args))
            result.bus = describe_bus(bus)
            bus.shutdown()
            say(f"      bus: {result.bus} ({result.bus_note or 'given on the command line'})")

        with Stage("identification experiments", result, say):
            result.experiments += campaign(ID_PRESETS)

        with Stage("identification", result, say):
            records = [read_log(rec.log_path) for rec in result.experiments]
            configs = {
                str(kind): default_config(
                    kind,
                    seed=config.seed,
                    progress=config.progress is not False,
                    **(QUICK_TRAINING if config.quick else {}),
                )
                for kind in ModelKind
            }
            identified = identify(records, configs)
            for path in save(identified, models_dir):
                say(f"      wrote {path}")
            result.identified = identified

        with Supervisor(ready_timeout=OBSERVER_READY_S) as supervisor:
            with Stage("observer", result, say):
                observer = supervisor.start_rig(
                    "rig observe", ["observe", *bus_args, "--models", str(models_dir)]
                )
                say(f"      rig observe running (pid {observer.pid}) with {models_dir}")
            with Stage("validation experiments", result, say):
                validation = campaign(VALIDATION_PRESETS)
                supervisor.check_alive()
                result.experiments += validation
                code = supervisor.stop(observer)
                if code != 0:
                    raise ExperimentError(
                        f"rig observe exited with code {code}: {observer.last_words()}"
                    )
                stopped = observer.result()
                if stopped is None:
                    raise ExperimentError(
                        f"rig observe stopped without its result report: {observer.last_words()}"
                    )
                result.observer_stats = stopped["stats"]
                say(f"      rig observe stopped: {fields_text(result.observer_stats)}")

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

        with Stage("diagnosis", result, say):
            from rig.demo.diagnosis import run_diagnosis_stage

            result.diagnosis = run_diagnosis_stage(
                models_dir,
                [rec.log_path for rec in result.experiments],
                out / "diagnosis",
                bus_args,
                seed=config.seed + len(result.experiments),
                progress=config.progress,
                say=say,
            )
            say(f"      wrote {result.diagnosis.calibration_path}")

        with Stage("generalization suite", result, say):
            from rig.suite import suite_report

            result.suite_section = suite_report(
                models_dir,
                out,
                records=identified.records,
                **(QUICK_SUITE if config.quick else {}),
            )
            say(f"      wrote {out / 'suite'}")

        with Stage("control", result, say), Supervisor() as supervisor:
            from rig.control.reference import PRESETS as CONTROL_PRESETS
            from rig.control.stage import run_control_stage

            supervisor.start_rig(
                "rig tcu (control)", ["tcu", *bus_args, "--clock", str(config.clock)]
            )
            bus = open_bus(namespace_from_bus_args(bus_args))
            try:
                stage = run_control_stage(
                    bus,
                    models=models_dir,
                    presets=QUICK_CONTROL_PRESETS if config.quick else CONTROL_PRESETS,
                    clock=config.clock,
                    out_dir=out / "control",
                    progress=config.progress,
                )
            finally:
                bus.shutdown()
            supervisor.check_alive()
            result.control_rows, result.control_table = stage.rows, stage.table
            result.control_figures = stage.figures
            say(f"      {len(stage.rows)} closed-loop runs; figures in {out / 'control'}")

        with Stage("report", result, say):
            result.report = write_demo_report(result, out)
            say(f"      wrote {result.report} and {out / 'metrics.json'}")
    return result
