"""The suite's section of an identification report: tables, coverage figure and markdown.

:func:`suite_report` is the one call ``rig identify --report`` and the main job make:
it runs :func:`rig.suite.run_suite` on the models just written, writes its tables to
``out_dir/suite/`` and the coverage figure of the run's training records against its
validation records and the suite families to ``out_dir/suite_coverage.png``, and
returns the markdown section (relative links) to append to ``report.md``.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from rig.suite.coverage import coverage_figure, suite_samples
from rig.suite.run import TEMPS_C, run_suite

#: A report's suite: every family at every temperature on the shipped unit and one drawn
#: unit, 20 s each (42 experiments, about a minute on this machine); the benchmark runs
#: the full suite (benchmarks/generalization.py).
REPORT_UNITS = 2
REPORT_DURATION_S = 20.0
COVERAGE_FILE = "suite_coverage.png"


def suite_report(
    models_dir: str | Path,
    out_dir: str | Path,
    records: Sequence[Any] = (),
    units: int | Iterable[int] = REPORT_UNITS,
    temps: Iterable[float] = TEMPS_C,
    duration: float = REPORT_DURATION_S,
    seed: int = 0,
) -> str:
    """Run the suite on ``models_dir`` and return the report section (markdown).

    ``records``: the campaign's records (anything with ``name``, ``is_training``,
    ``pcsv_duty``, ``sol_duty`` and ``p_eff``); with training records among them the
    section has the coverage figure of those against the validation records and the suite
    families. Raises what :func:`run_suite` raises (a bad models directory or argument).
    """
    out_dir = Path(out_dir)
    table = run_suite(
        models_dir,
        units=units,
        temps=temps,
        duration=duration,
        seed=seed,
        out_dir=out_dir / "suite",
    )
    lines = [
        "## Generalization suite",
        "",
        "Held-out signal families (their seeds are never used for training or selection) at "
        "several oil temperatures and on units drawn from the production tolerance band, "
        f"offline on the plant, {duration:g} s each (docs/suite.md). Tables: "
        "[suite/suite.csv](suite/suite.csv), [suite/suite.json](suite/suite.json).",
        "",
        table.markdown(),
    ]
    training = {r.name: r for r in records if r.is_training}
    if training:
        tests: dict[str, Any] = {r.name: r for r in records if not r.is_training}
        tests.update(suite_samples(duration, run_seed=seed))
        coverage_figure(training, tests, out_dir / COVERAGE_FILE, title="validations and suite")
        lines += [
            "### Coverage",
            "",
            "Grey: where the training records' samples lie; colours: the validations and the "
            "suite families (legend: share of samples in trained duty-plane cells).",
            "",
            f"![coverage]({COVERAGE_FILE})",
            "",
        ]
    return "\n".join(lines)
