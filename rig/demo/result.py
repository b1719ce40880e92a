"""What ``rig demo`` is given and what it produced: shared by the run and its report."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rig.campaign.campaign import ExperimentRecord
from rig.demo.diagnosis import DiagnosisStage
from rig.demo.live import LiveObserverRun
from rig.ident.pipeline import Identified
from rig.vocab import Clock


@dataclass
class DemoConfig:
    out_dir: Path = Path("out")
    clock: Clock = Clock.LOCKSTEP
    quick: bool = False
    #: python-can flags for every process; empty: the configured bus, else a private one.
    bus_args: Sequence[str] = ()
    seed: int = 0
    progress: bool | None = None


@dataclass
class DemoResult:
    bus: str = ""
    bus_note: str = ""
    clock: Clock = Clock.LOCKSTEP
    stage_seconds: dict[str, float] = field(default_factory=dict)
    experiments: list[ExperimentRecord] = field(default_factory=list)
    identified: Identified | None = None
    live: list[LiveObserverRun] = field(default_factory=list)
    #: The live observer's ``result`` report at stop: ``stats`` (its counts and latencies).
    observer_stats: dict[str, Any] = field(default_factory=dict)
    #: The diagnosis stage: the calibration and its faulty experiments scored.
    diagnosis: DiagnosisStage | None = None
    #: The generalization suite's report section (markdown), run on the identified models.
    suite_section: str = ""
    #: The control stage's metrics rows (rig.control.metrics) and its figures.
    control_rows: list[dict[str, Any]] = field(default_factory=list)
    control_table: str = ""
    control_figures: list[Path] = field(default_factory=list)
    report: Path | None = None
