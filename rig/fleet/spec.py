"""The fleet description (TOML) and the reproducible draw of its units.

A fleet file names the plant parameters that vary from unit to unit, the oil
temperatures, the experiments, the number of units and the seed::

    units = 1000
    seed = 7
    oil_temps_c = [40.0]
    experiments = ["mpc-slow", "mpc-step", "apc-slow", "apc-step", "combined"]
    recipe = "robust"          # identify tasks: the training recipe (default: the identifier's)

    [params."apc.sol_coil_resistance_ohm"]
    tolerance = 0.2            # normal: 3 sigma; uniform: half-width (the TOML's units)
    distribution = "normal"    # or "uniform"; nominal defaults to the shipped value

Unit ``i`` is drawn from its own generator, ``SeedSequence(seed, spawn_key=(i,))``, so
it is the same whatever the number of units, workers or the order tasks run in.
Every user mistake is a :class:`~rig.errors.ConfigError` naming the file and key.
Format reference: docs/fleet.md.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import tomllib

from rig import MODELS_DIR
from rig.errors import ConfigError
from rig.ident.recipe import DEFAULT_RECIPE, RECIPES
from rig.plant import OIL_TEMP_RANGE_C, PlantParams, load_params
from rig.plant.params import ORDERED, POSITIVE, RANGES
from rig.profiles import PRESETS
from rig.suite.families import FAMILIES as SUITE_FAMILIES
from rig.vocab import PresetName

#: A fleet file is read only up to this size (bytes) and nesting depth.
MAX_FILE_BYTES = 1 << 20
MAX_DEPTH = 4
MAX_UNITS = 1_000_000
DISTRIBUTIONS = ("normal", "uniform")
#: A truncated-normal draw gives up after this many rejections (nominal far outside the range).
MAX_REJECTIONS = 1000
#: A unit whose draws break an ordering of the plant's parameters is redrawn this many times.
MAX_REDRAWS = 100
#: Validations 1-5, the default experiments.
VALIDATIONS = tuple(
    p.value
    for p in (
        PresetName.MPC_SLOW,
        PresetName.MPC_STEP,
        PresetName.APC_SLOW,
        PresetName.APC_STEP,
        PresetName.COMBINED,
    )
)
TOP_KEYS = {
    "units",
    "seed",
    "oil_temps_c",
    "experiments",
    "noise",
    "models",
    "families",
    "recipe",
    "params",
}
PARAM_KEYS = {"nominal", "tolerance", "tolerance_percent", "distribution"}
FAMILIES = ("rnn", "arx", "hammerstein", "arx_oe", "hammerstein_oe")


@dataclass(frozen=True)
class Variation:
    """One varying parameter: nominal, tolerance (absolute) and distribution."""

    key: str
    nominal: float
    tolerance: float
    distribution: str
    lo: float | None
    hi: float | None

    def draw(self, rng: np.random.Generator, source: str) -> float:
        """One value: normal with sigma = tolerance / 3, truncated at the documented range; or
        uniform over nominal +- tolerance (inside the range, checked when the file is read)."""
        if self.tolerance == 0.0:
            return self.nominal
        if self.distribution == "uniform":
            return float(rng.uniform(self.nominal - self.tolerance, self.nominal + self.tolerance))
        sigma = self.tolerance / 3.0
        for _ in range(MAX_REJECTIONS):
            value = float(self.nominal + sigma * rng.standard_normal())
            if _inside(self.key, value):
                return value
        raise ConfigError(f"{source}: params.{self.key}: draws keep leaving the documented range")


@dataclass(frozen=True)
class Experiment:
    """A preset by name, or a CSV trajectory (columns t,pcsv_duty,sol_duty)."""

    name: str
    csv: str | None = None


@dataclass(frozen=True)
class FleetSpec:
    """A validated fleet description."""

    source: str
    units: int
    seed: int
    oil_temps_c: tuple[float, ...]
    experiments: tuple[Experiment, ...]
    variations: tuple[Variation, ...]
    noise: bool = True
    models: str = str(MODELS_DIR)
    families: tuple[str, ...] = ("rnn",)
    text: str = field(default="", repr=False)
    #: The training recipe of ``identify`` tasks (rig.ident.recipe.RECIPES).
    recipe: str = DEFAULT_RECIPE

    def unit_overrides(self, unit: int) -> dict[str, float]:
        """Unit ``unit``'s parameter values ``{"section.key": value}``, the same on every call."""
        if not 0 <= unit < self.units:
            raise ConfigError(f"{self.source}: unit {unit} outside 0..{self.units - 1}")
        rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(unit,)))
        for _ in range(MAX_REDRAWS):
            values = {v.key: v.draw(rng, self.source) for v in self.variations}
            if _ordered(values):
                return values
        raise ConfigError(
            f"{self.source}: unit {unit}: draws keep breaking an ordering of the plant "
            "parameters (narrow the tolerances)"
        )

    def unit_params(self, unit: int) -> PlantParams:
        return load_params(overrides=self.unit_overrides(unit))

    def noise_seed(self, unit: int, oil_temp_c: float, experiment: str) -> int:
        """The sensor-noise seed of one run: keyed by unit, temperature and experiment name."""
        key = (unit, round(oil_temp_c * 100) & 0xFFFFFFFF, zlib.crc32(experiment.encode()))
        return int(np.random.SeedSequence(self.seed, spawn_key=key).generate_state(1)[0])


def _range(key: str):
    return RANGES.get(key, POSITIVE)


def _inside(key: str, value: float) -> bool:
    return _range(key).violation(value) is None


_SHIPPED: PlantParams | None = None


def _shipped() -> PlantParams:
    global _SHIPPED
    if _SHIPPED is None:
        _SHIPPED = load_params()
    return _SHIPPED


def _ordered(values: Mapping[str, float]) -> bool:
    base = _shipped()
    get = lambda k: values.get(k, base[k])  # noqa: E731
    return all(get(small) < get(large) for small, large in ORDERED)


def _depth(value: Any, level: int = 0) -> int:
    if isinstance(value, dict):
        return max([_depth(v, level + 1) for v in value.values()], default=level + 1)
    if isinstance(value, list):
        return max([_depth(v, level + 1) for v in value], default=level + 1)
    return level


def _number(source: str, key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{source}: {key} = {value!r}: must be a number")
    if not math.isfinite(value):
        raise ConfigError(f"{source}: {key} = {value}: must be finite")
    return float(value)


def _integer(source: str, key: str, value: Any, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ConfigError(f"{source}: {key} = {value!r}: must be an integer in {lo}..{hi}")
    return value


def read_fleet(path: str | Path) -> FleetSpec:
    """Read and validate a fleet file (bounded in size and depth before parsing)."""
    path = Path(path)
    try:
        with path.open("rb") as handle:
            blob = handle.read(MAX_FILE_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such fleet file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
    if len(blob) > MAX_FILE_BYTES:
        raise ConfigError(f"{path}: larger than {MAX_FILE_BYTES} bytes: not a fleet file")
    try:
        text = blob.decode()
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a TOML text file (not UTF-8)") from None
    return parse_fleet(text, str(path), base=path.parent)


def parse_fleet(text: str, source: str = "fleet", base: Path | None = None) -> FleetSpec:
    """Validate a fleet description given as TOML text; CSV paths are relative to ``base``."""
    if len(text.encode()) > MAX_FILE_BYTES:
        raise ConfigError(f"{source}: larger than {MAX_FILE_BYTES} bytes: not a fleet file")
    if text.count("[") + text.count("{") > 20_000:
        raise ConfigError(f"{source}: too many tables or arrays for a fleet file")
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None
    if _depth(raw) > MAX_DEPTH:
        raise ConfigError(f"{source}: nested deeper than {MAX_DEPTH} levels: not a fleet file")
    unknown = sorted(set(raw) - TOP_KEYS)
    if unknown:
        raise ConfigError(
            f"{source}: unknown key {unknown[0]} (known: {', '.join(sorted(TOP_KEYS))})"
        )
    for key in ("units", "seed"):
        if key not in raw:
            raise ConfigError(f"{source}: missing key {key}")
    units = _integer(source, "units", raw["units"], 1, MAX_UNITS)
    seed = _integer(source, "seed", raw["seed"], 0, 2**63 - 1)
    temps_raw = raw.get("oil_temps_c", [40.0])
    if not isinstance(temps_raw, list) or not temps_raw:
        raise ConfigError(f"{source}: oil_temps_c must be a non-empty list of temperatures (C)")
    lo, hi = OIL_TEMP_RANGE_C
    temps = []
    for i, t in enumerate(temps_raw):
        value = _number(source, f"oil_temps_c[{i}]", t)
        if not lo <= value <= hi:
            raise ConfigError(
                f"{source}: oil_temps_c[{i}] = {value:g}: must be within {lo:g}..{hi:g} C"
            )
        if value in temps:
            raise ConfigError(f"{source}: oil_temps_c[{i}] = {value:g}: listed twice")
        temps.append(value)
    experiments = _experiments(source, raw.get("experiments", list(VALIDATIONS)), base)
    noise = raw.get("noise", True)
    if not isinstance(noise, bool):
        raise ConfigError(f"{source}: noise = {noise!r}: must be true or false")
    models = raw.get("models", str(MODELS_DIR))
    if not isinstance(models, str) or not models:
        raise ConfigError(f"{source}: models = {models!r}: must be a models directory")
    models_path = Path(models)
    if base is not None and not models_path.is_absolute():
        models_path = base / models_path
    families = raw.get("families", ["rnn"])
    if not isinstance(families, list) or not families:
        raise ConfigError(f"{source}: families must be a non-empty list of {', '.join(FAMILIES)}")
    for i, fam in enumerate(families):
        if fam not in FAMILIES:
            raise ConfigError(
                f"{source}: families[{i}] = {fam!r}: unknown model family "
                f"(known: {', '.join(FAMILIES)})"
            )
    recipe = raw.get("recipe", DEFAULT_RECIPE)
    if recipe not in RECIPES:
        raise ConfigError(
            f"{source}: recipe = {recipe!r}: unknown training recipe (known: {', '.join(RECIPES)})"
        )
    params = raw.get("params", {})
    if not isinstance(params, dict):
        raise ConfigError(f"{source}: params must be a table of parameter tables")
    variations = tuple(_variation(source, key, params[key]) for key in sorted(params))
    spec = FleetSpec(
        source,
        units,
        seed,
        tuple(temps),
        experiments,
        variations,
        noise,
        str(models_path),
        tuple(dict.fromkeys(families)),
        text,
        recipe,
    )
    nominal = {v.key: v.nominal for v in variations}
    if not _ordered(nominal):
        small, large = next(
            (s, g)
            for s, g in ORDERED
            if not nominal.get(s, _shipped()[s]) < nominal.get(g, _shipped()[g])
        )
        raise ConfigError(f"{source}: params: nominal {small} must be < {large}")
    return spec


def _experiments(source: str, value: Any, base: Path | None) -> tuple[Experiment, ...]:
    if not isinstance(value, list) or not value:
        raise ConfigError(f"{source}: experiments must be a non-empty list of presets or tables")
    out: list[Experiment] = []
    for i, item in enumerate(value):
        where = f"experiments[{i}]"
        if isinstance(item, str):
            if item not in PRESETS and item not in SUITE_FAMILIES:
                raise ConfigError(
                    f"{source}: {where} = {item!r}: unknown preset or suite family (presets: "
                    f"{', '.join(PRESETS)}; families: {', '.join(SUITE_FAMILIES)}; "
                    'a CSV profile is {name = "...", csv = "FILE"})'
                )
            exp = Experiment(item)
        elif isinstance(item, dict):
            extra = sorted(set(item) - {"name", "csv"})
            if extra:
                raise ConfigError(f"{source}: {where}: unknown key {extra[0]} (known: name, csv)")
            name, csv = item.get("name"), item.get("csv")
            if not isinstance(name, str) or not name or name in PRESETS or name in SUITE_FAMILIES:
                raise ConfigError(
                    f"{source}: {where}.name must be a new name (not a preset's or a family's)"
                )
            if not isinstance(csv, str) or not csv:
                raise ConfigError(f"{source}: {where}.csv must be a CSV file path")
            path = Path(csv)
            if base is not None and not path.is_absolute():
                path = base / path
            if not path.is_file():
                raise ConfigError(f"{source}: {where}.csv = {csv!r}: no such file")
            exp = Experiment(name, str(path))
        else:
            raise ConfigError(f"{source}: {where} must be a preset name or a {{name, csv}} table")
        if any(e.name == exp.name for e in out):
            raise ConfigError(f"{source}: {where} = {exp.name!r}: listed twice")
        out.append(exp)
    return tuple(out)


def _variation(source: str, key: str, table: Any) -> Variation:
    where = f"params.{key}"
    shipped = _shipped()
    try:
        shipped_value = shipped[key]
    except KeyError:
        raise ConfigError(f"{source}: {where}: unknown plant parameter") from None
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: {where} must be a table (nominal, tolerance, distribution)")
    extra = sorted(set(table) - PARAM_KEYS)
    if extra:
        raise ConfigError(
            f"{source}: {where}.{extra[0]}: unknown key (known: {', '.join(sorted(PARAM_KEYS))})"
        )
    nominal = _number(source, f"{where}.nominal", table.get("nominal", shipped_value))
    problem = _range(key).violation(nominal)
    if problem:
        raise ConfigError(f"{source}: {where}.nominal = {nominal:g}: out of range: {problem}")
    if ("tolerance" in table) == ("tolerance_percent" in table):
        raise ConfigError(f"{source}: {where}: give one of tolerance, tolerance_percent")
    if "tolerance" in table:
        tol = _number(source, f"{where}.tolerance", table["tolerance"])
    else:
        pct = _number(source, f"{where}.tolerance_percent", table["tolerance_percent"])
        tol = abs(nominal) * pct / 100.0
    if tol < 0:
        raise ConfigError(f"{source}: {where}.tolerance = {tol:g}: must be >= 0")
    dist = table.get("distribution", "normal")
    if dist not in DISTRIBUTIONS:
        raise ConfigError(
            f"{source}: {where}.distribution = {dist!r}: must be one of {', '.join(DISTRIBUTIONS)}"
        )
    rng = _range(key)
    if dist == "uniform":
        for end in (nominal - tol, nominal + tol):
            problem = rng.violation(end)
            if problem:
                raise ConfigError(
                    f"{source}: {where}: uniform {nominal:g} +- {tol:g} leaves the documented "
                    f"range ({end:g}: {problem})"
                )
    return Variation(key, nominal, tol, dist, rng.lo, rng.hi)
