"""The control stage of the main job: PI and MPC with sensor feedback, MPC sensorless.

:func:`run_control_stage` runs every case of :data:`CASES` on every shift preset over
one bus on which a TCU runs (lockstep by default) and returns the metrics rows and
their Markdown table; with ``out_dir`` it writes one figure per preset and a JSON of
the rows.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

import rig
from rig.control.controllers import make_controller
from rig.control.loop import ControlLoop, ControlRun
from rig.control.metrics import metrics_table, run_metrics
from rig.control.model import ControlModel
from rig.control.reference import PRESETS, build_reference
from rig.vocab import Clock

#: (controller, feedback) of the stage, in table order.
CASES = (("pi", "sensor"), ("mpc", "sensor"), ("mpc", "observer"))


@dataclass
class ControlStage:
    """The stage's runs, one metrics row per run, and their table."""

    runs: list[ControlRun] = field(default_factory=list)
    rows: list[dict[str, Any]] = field(default_factory=list)
    figures: list[Path] = field(default_factory=list)

    @property
    def table(self) -> str:
        return metrics_table(self.rows)


def run_control_stage(
    bus: can.BusABC,
    models: Path = rig.MODELS_DIR,
    presets: Sequence[str] = PRESETS,
    cases: Sequence[tuple[str, str]] = CASES,
    clock: Clock = Clock.LOCKSTEP,
    out_dir: Path | None = None,
    timeout_s: float = 1.0,
    progress: bool | None = None,
) -> ControlStage:
    """Run ``cases`` on ``presets`` over ``bus`` (a TCU answers on it); see the module doc."""
    model = ControlModel.load(models)
    loop = ControlLoop(bus, model)
    stage = ControlStage()
    for preset in presets:
        reference = build_reference(preset)
        runs = []
        for name, feedback in cases:
            run = loop.run(
                reference,
                make_controller(name, model),
                feedback=feedback,
                clock=clock,
                timeout_s=timeout_s,
                progress=progress,
            )
            runs.append(run)
            stage.rows.append(run_metrics(run))
        stage.runs += runs
        if out_dir is not None:
            from rig.control.plot import plot_runs

            out_dir.mkdir(parents=True, exist_ok=True)
            stage.figures.append(
                plot_runs(runs, out_dir / f"control-{preset}.png", title=f"{preset}, {clock}")
            )
    if out_dir is not None:
        (out_dir / "control-metrics.json").write_text(json.dumps(stage.rows, indent=1) + "\n")
    return stage
