"""``run_suite``: every family x oil temperature x unit, offline on the plant, scored like
the identifier.

Each experiment runs the family's profile through :func:`rig.plant.simulate` (the
TCU's plant, no bus) with the unit's parameters and oil temperature, low-passes
duties and pressures as the identifier does (:func:`rig.ident.dataset.record_from_arrays`
at the cut-off in the model's ``prefilter`` header) and scores the combined model
from :func:`rig.observer.models.load_observer_model` with
:func:`rig.ident.metrics.error_metrics`, one step ahead and in free run, from the
model's first ``n0`` steps on, exactly as ``rig identify`` scores its validations.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import sys
import tempfile
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from tqdm import tqdm

from rig.errors import ConfigError
from rig.suite.families import DURATION_S, Family, check_seeds, resolve
from rig.suite.units import Unit, draw_unit, write_unit

if TYPE_CHECKING:
    from rig.ident.metrics import Evaluation

#: The issue's bars (every family, unit and temperature).
BARS = {"one_step_p99": 0.15, "free_run_fit": 92.0, "free_run_p99": 0.5}
#: Oil temperatures of the full suite (C).
TEMPS_C = (-20.0, 40.0, 90.0)
#: Units of the full suite: the shipped unit (0) and five drawn from the tolerance band.
UNITS = 6
#: Root entropy of the sensor-noise seeds (one per family, unit and temperature).
NOISE_SEED = 5011
#: Metrics where smaller is better; the others (fit) larger is better.
SMALLER_BETTER = (
    "one_step_rmse",
    "one_step_p99",
    "one_step_max",
    "free_run_rmse",
    "free_run_p99",
    "free_run_max",
)


@dataclass(frozen=True)
class SuiteRow:
    """One experiment: a family at one seed, oil temperature and unit, and its scores (bar, %)."""

    family: str
    seed: int
    oil_temp_c: float
    unit: str
    unit_index: int
    steps: int
    one_step_rmse: float
    one_step_p99: float
    one_step_max: float
    free_run_rmse: float
    free_run_fit: float
    free_run_p99: float
    free_run_max: float

    @property
    def passes(self) -> bool:
        """Whether the row meets every bar of :data:`BARS`."""
        return (
            self.one_step_p99 <= BARS["one_step_p99"]
            and self.free_run_fit >= BARS["free_run_fit"]
            and self.free_run_p99 <= BARS["free_run_p99"]
        )


METRICS = tuple(f.name for f in fields(SuiteRow) if f.name.startswith(("one_step", "free_run")))


@dataclass(frozen=True)
class Spread:
    """A metric over a group of rows: median, the 90 % worst-side percentile, and the worst."""

    metric: str
    median: float
    p90: float
    worst: float


@dataclass
class SuiteTable:
    """The suite's rows with the models, seed and bars they were scored against."""

    models: str
    seed: int
    rows: list[SuiteRow] = field(default_factory=list)
    units: list[Unit] = field(default_factory=list)

    def spreads(self, by: Sequence[str]) -> dict[tuple, list[Spread]]:
        """``{group key: [Spread per metric]}`` grouping rows by the fields ``by``
        (e.g. ``("family",)``, ``("family", "oil_temp_c")``; ``()``: all rows)."""
        groups: dict[tuple, list[SuiteRow]] = {}
        for row in self.rows:
            groups.setdefault(tuple(getattr(row, k) for k in by), []).append(row)
        return {key: _spreads(rows) for key, rows in groups.items()}

    def to_records(self) -> list[dict[str, Any]]:
        return [{**asdict(row), "passes": row.passes} for row in self.rows]

    def csv_text(self) -> str:
        out = io.StringIO()
        writer = csv.DictWriter(out, fieldnames=[*(f.name for f in fields(SuiteRow)), "passes"])
        writer.writeheader()
        writer.writerows(self.to_records())
        return out.getvalue()

    def json_text(self) -> str:
        """The table as strict JSON (a non-finite metric, e.g. a flat record's fit, is null)."""
        document = {
            "models": self.models,
            "seed": self.seed,
            "bars": BARS,
            "units": {u.name: dict(u.overrides) for u in self.units},
            "rows": [
                {
                    k: None if isinstance(v, float) and not math.isfinite(v) else v
                    for k, v in r.items()
                }
                for r in self.to_records()
            ],
        }
        return json.dumps(document, indent=2, allow_nan=False) + "\n"

    def write(self, out_dir: str | Path) -> list[Path]:
        """``suite.csv``, ``suite.json`` and ``units/<unit>.toml`` (``--plant-params`` files)."""
        out_dir = Path(out_dir)
        written = [
            _write_text(out_dir / "suite.csv", self.csv_text()),
            _write_text(out_dir / "suite.json", self.json_text()),
        ]
        for unit in self.units:
            if unit.index:
                written.append(write_unit(unit, out_dir / "units" / f"{unit.name}.toml"))
        return written

    def markdown(self) -> str:
        """The report section: pass count, spreads by family, temperature and unit, every row."""
        n_pass = sum(row.passes for row in self.rows)
        lines = [
            f"Models {self.models}, suite seed {self.seed}: {n_pass} of {len(self.rows)} "
            f"experiments meet every bar (one-step p99 <= {BARS['one_step_p99']:g} bar, "
            f"free-run fit >= {BARS['free_run_fit']:g} %, free-run p99 <= "
            f"{BARS['free_run_p99']:g} bar).",
            "",
        ]
        for by in (("family",), ("oil_temp_c",), ("unit",), ("family", "oil_temp_c")):
            lines += [f"### By {' x '.join(by)}", "", *spread_table(self, by), ""]
        lines += [
            "### Every experiment",
            "",
            "| family | seed | oil C | unit | one-step p99 | free-run fit % | free-run p99 | "
            "free-run max | bars |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for r in self.rows:
            lines.append(
                f"| {r.family} | {r.seed} | {r.oil_temp_c:g} | {r.unit} | {_f(r.one_step_p99)} | "
                f"{r.free_run_fit:.1f} | {_f(r.free_run_p99)} | {_f(r.free_run_max)} | "
                f"{'pass' if r.passes else 'FAIL'} |"
            )
        return "\n".join(lines) + "\n"


def spread_table(table: SuiteTable, by: Sequence[str]) -> list[str]:
    """Markdown rows: per group, median / p90 / worst of the three barred metrics."""
    head = " | ".join(by)
    lines = [
        f"| {head} | n | one-step p99 (med / p90 / worst) | free-run fit % (med / p90 / worst) | "
        "free-run p99 (med / p90 / worst) | pass |",
        "|" + "---|" * (len(by) + 5),
    ]
    counts: dict[tuple, list[bool]] = {}
    for row in table.rows:
        counts.setdefault(tuple(getattr(row, k) for k in by), []).append(row.passes)
    for key, spreads in table.spreads(by).items():
        s = {sp.metric: sp for sp in spreads}
        cells = [
            " / ".join(_f(v) for v in (s[m].median, s[m].p90, s[m].worst))
            for m in ("one_step_p99", "free_run_fit", "free_run_p99")
        ]
        passed = counts[key]
        lines.append(
            "| "
            + " | ".join(f"{k:g}" if isinstance(k, float) else str(k) for k in key)
            + f" | {len(passed)} | "
            + " | ".join(cells)
            + f" | {sum(passed)}/{len(passed)} |"
        )
    return lines


def _f(x: float) -> str:
    return f"{x:.3f}" if abs(x) < 100 else f"{x:.4g}"


def _spreads(rows: list[SuiteRow]) -> list[Spread]:
    out = []
    for metric in METRICS:
        values = np.array([getattr(r, metric) for r in rows], dtype=float)
        smaller = metric in SMALLER_BETTER
        out.append(
            Spread(
                metric,
                float(np.median(values)),
                float(np.percentile(values, 90 if smaller else 10)),
                float(values.max() if smaller else values.min()),
            )
        )
    return out


def _write_text(path: Path, text: str) -> Path:
    """Write via a temporary in the same directory: the old file stays until the new is whole."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as handle:
            handle.write(text)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _units(units: int | Iterable[int]) -> list[Unit]:
    if isinstance(units, (int, np.integer)) and not isinstance(units, bool):
        if units < 1:
            raise ConfigError(f"units must be at least 1, got {units}")
        indices: list[int] = list(range(int(units)))
    else:
        indices = list(units)  # type: ignore[arg-type]
        if not indices:
            raise ConfigError("no unit given")
    return [draw_unit(i) for i in indices]


def noise_seed(family_seed: int, unit_index: int, oil_temp_c: float) -> int:
    """The plant's sensor-noise seed for one experiment (independent of the other experiments)."""
    temp_key = round(oil_temp_c * 100) + 100_000
    entropy = [NOISE_SEED, int(family_seed), int(unit_index), temp_key]
    return int(np.random.SeedSequence(entropy).generate_state(1)[0])


def _simulate(profile, unit: Unit, oil_temp_c: float, seed: int):
    """The one call into the plant: the TCU's own simulation, no bus."""
    from rig.plant import simulate

    return simulate(profile, params=unit.params, oil_temp_c=oil_temp_c, seed=seed)


def _score(model, family: Family, sim, cutoff_hz: float | None) -> Evaluation:
    """The identifier's filtering and evaluation on one simulated run."""
    from rig.ident.dataset import record_from_arrays
    from rig.ident.evaluation import evaluate_model

    record = record_from_arrays(
        family.name,
        sim.pcsv_duty,
        sim.sol_duty,
        sim.p_eff,
        sim.p_line,
        kind=str(family.kind),
        cutoff_hz=cutoff_hz,
    )
    evaluation, _predictions = evaluate_model(model, record.inputs("combined"), record.p_eff)
    return evaluation


def run_suite(
    models_dir: str | Path,
    units: int | Iterable[int] = UNITS,
    temps: Iterable[float] = TEMPS_C,
    families: Iterable[str | Family] | None = None,
    seed: int = 0,
    duration: float = DURATION_S,
    out_dir: str | Path | None = None,
    progress: Callable[[Iterable], Iterable] | None = None,
) -> SuiteTable:
    """Score the combined model in ``models_dir`` on every family x oil temperature x unit.

    ``units``: a count ``n`` (unit 0, the shipped unit, and units 1..n-1 drawn from the
    production tolerance band) or explicit unit indices. ``temps``: oil temperatures (C).
    ``families``: names or :class:`~rig.suite.families.Family` objects (default: all).
    ``seed`` shifts every family's seed; a seed that equals a training or selection
    preset's is refused (:class:`~rig.errors.ConfigError`) before anything runs.
    ``duration``: seconds per experiment. With ``out_dir`` the table is also written
    there (:meth:`SuiteTable.write`). Progress shows only on a terminal.
    """
    from rig.observer.models import load_observer_model

    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"suite seed must be a non-negative integer, got {seed!r}")
    chosen = resolve(families)
    check_seeds((f.name, f.seed + seed) for f in chosen)
    temps = [float(t) for t in temps]
    if not temps:
        raise ConfigError("no oil temperature given")
    model = load_observer_model(Path(models_dir))
    prefilter = model.prefilter
    cutoff = float(prefilter["cutoff_hz"]) if prefilter else None
    unit_list = _units(units)
    profiles = {f.name: f.profile(duration, seed) for f in chosen}
    grid = [(u, t, f) for u in unit_list for t in temps for f in chosen]
    wrap = progress or (
        lambda it: tqdm(it, total=len(grid), desc="suite", disable=not sys.stderr.isatty())
    )
    table = SuiteTable(str(models_dir), int(seed), units=unit_list)
    for unit, temp, family in wrap(grid):
        profile = profiles[family.name]
        family_seed = int(profile.meta["seed"])
        sim = _simulate(profile, unit, temp, noise_seed(family_seed, unit.index, temp))
        evaluation = _score(model, family, sim, cutoff)
        one, free = evaluation.one_step, evaluation.free_run
        table.rows.append(
            SuiteRow(
                family=family.name,
                seed=family_seed,
                oil_temp_c=temp,
                unit=unit.name,
                unit_index=unit.index,
                steps=len(sim.t),
                one_step_rmse=one.rmse,
                one_step_p99=one.p99_abs,
                one_step_max=one.max_abs,
                free_run_rmse=free.rmse,
                free_run_fit=free.fit_percent,
                free_run_p99=free.p99_abs,
                free_run_max=free.max_abs,
            )
        )
    if out_dir is not None:
        table.write(out_dir)
    return table
