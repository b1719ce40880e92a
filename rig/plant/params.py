"""Plant parameters: the shipped documented TOML, user overrides and their validation.

>>> from rig.plant import load_params
>>> params = load_params()
>>> params["apc.sol_coil_resistance_ohm"]
3.2
>>> params.replace({"apc.sol_coil_resistance_ohm": 3.4})["apc.sol_coil_resistance_ohm"]
3.4
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import tomllib

from rig.errors import ConfigError

DEFAULT_PARAMS_PATH = Path(__file__).with_name("default_params.toml")
#: A parameter file larger than this is refused unread (the shipped one is a few kB).
MAX_PARAMS_BYTES = 1 << 20


@dataclass(frozen=True)
class Range:
    """Allowed interval of one parameter; ``None`` is unbounded."""

    lo: float | None = 0.0
    hi: float | None = None
    lo_open: bool = True
    hi_open: bool = False

    def violation(self, value: float) -> str | None:
        if self.lo is not None and (value <= self.lo if self.lo_open else value < self.lo):
            return f"must be {'>' if self.lo_open else '>='} {self.lo:g}"
        if self.hi is not None and (value >= self.hi if self.hi_open else value > self.hi):
            return f"must be {'<' if self.hi_open else '<='} {self.hi:g}"
        return None


POSITIVE = Range()
NON_NEGATIVE = Range(lo_open=False)

#: Ranges of the parameters that may be other than strictly positive, or are bounded above.
#: Every other shipped parameter must be > 0.
RANGES: dict[str, Range] = {
    "oil.discharge_coefficient": Range(0.0, 1.0),
    "oil.entrained_air_percent": Range(0.0, 10.0, lo_open=False),
    "oil.viscous_damping_fraction": Range(0.0, 1.0, lo_open=False),
    "oil.flow_force_coefficient": Range(0.0, 1.0, lo_open=False),
    "oil.cavitation_pressure_bar": Range(-1.0, 0.0, lo_open=True, hi_open=False),
    "electrical.diode_drop_v": NON_NEGATIVE,
    "electrical.copper_tempco_per_k": Range(0.0, 0.01, lo_open=False),
    "electrical.coil_reference_temp_c": Range(-40.0, 150.0, lo_open=False),
    "pump.leakage_cm3_s_per_bar": NON_NEGATIVE,
    "mpc.poppet_spring_preload_n": NON_NEGATIVE,
    "mpc.poppet_damping_n_s_per_m": NON_NEGATIVE,
    "mpc.pilot_damper_cm3_per_bar": NON_NEGATIVE,
    "mpc.pilot_leakage_cm3_s_per_bar": NON_NEGATIVE,
    "mpc.regulator_spring_preload_n": NON_NEGATIVE,
    "mpc.regulator_damping_n_s_per_m": NON_NEGATIVE,
    "mpc.regulator_friction_n": NON_NEGATIVE,
    "mpc.regulator_overlap_mm": NON_NEGATIVE,
    "mpc.line_extra_compliance_cm3_per_bar": NON_NEGATIVE,
    "mpc.line_leakage_cm3_s_per_bar": NON_NEGATIVE,
    "mpc.feed_valve_damping_n_s_per_m": NON_NEGATIVE,
    "mpc.feed_valve_overlap_mm": NON_NEGATIVE,
    "mpc.feed_extra_compliance_cm3_per_bar": NON_NEGATIVE,
    "mpc.feed_leakage_cm3_s_per_bar": NON_NEGATIVE,
    "apc.sol_pwm_frequency_hz": Range(10.0, 1000.0, lo_open=False),
    "apc.ball_spring_preload_n": NON_NEGATIVE,
    "apc.ball_damping_n_s_per_m": NON_NEGATIVE,
    "apc.signal_damper_cm3_per_bar": NON_NEGATIVE,
    "apc.feedback_valve_spring_preload_n": NON_NEGATIVE,
    "apc.feedback_valve_damping_n_s_per_m": NON_NEGATIVE,
    "apc.feedback_valve_friction_n": NON_NEGATIVE,
    "apc.feedback_valve_underlap_mm": NON_NEGATIVE,
    "apc.engaging_damper_cm3_per_bar": NON_NEGATIVE,
    "apc.engaging_leakage_cm3_s_per_bar": NON_NEGATIVE,
    "apc.return_spring_preload_n": NON_NEGATIVE,
    "apc.return_spring_rate_n_per_mm": NON_NEGATIVE,
    "apc.seal_friction_n": NON_NEGATIVE,
    "apc.disengaging_supply_bar": NON_NEGATIVE,
    "apc.disengaging_damper_cm3_per_bar": NON_NEGATIVE,
    "apc.vent_start_mm": NON_NEGATIVE,
    "sensor.lag_ms": Range(0.01, 100.0, lo_open=False),
    "sensor.noise_rms_bar": Range(0.0, 5.0, lo_open=False),
    "numerics.substep_ms": Range(0.001, 10.0, lo_open=False),
}

#: Relations between parameters: (smaller key, larger key).
ORDERED: tuple[tuple[str, str], ...] = (
    ("oil.viscosity_100c_cst", "oil.viscosity_40c_cst"),
    ("oil.critical_pressure_min_bar", "oil.critical_pressure_bar"),
    ("mpc.regulator_overlap_mm", "mpc.regulator_stroke_mm"),
    ("mpc.feed_valve_cut_mm", "mpc.feed_valve_stroke_mm"),
    ("apc.piston_fill_stroke_mm", "apc.piston_max_stroke_mm"),
    ("apc.feedback_valve_underlap_mm", "apc.feedback_valve_port_opening_mm"),
    ("apc.feedback_valve_port_opening_mm", "apc.feedback_valve_stroke_mm"),
)


@dataclass(frozen=True)
class PlantParams:
    """Validated physical parameters, ``values[section][key]`` in the TOML's units."""

    values: Mapping[str, Mapping[str, float]]
    source: str = str(DEFAULT_PARAMS_PATH)

    def __getitem__(self, dotted: str) -> float:
        section, _, key = dotted.partition(".")
        try:
            return self.values[section][key]
        except KeyError:
            raise KeyError(dotted) from None

    def replace(self, overrides: Mapping[str, float], source: str = "overrides") -> PlantParams:
        """A copy with ``{"section.key": value}`` overrides applied and validated."""
        nested: dict[str, dict[str, object]] = {}
        for dotted, value in overrides.items():
            section, _, key = dotted.partition(".")
            nested.setdefault(section, {})[key] = value
        return _merge(self, nested, source)

    def as_dict(self) -> dict[str, dict[str, float]]:
        return {section: dict(keys) for section, keys in self.values.items()}


def _read_toml(path: Path) -> dict:
    """The TOML document in ``path``, read only if it is at most :data:`MAX_PARAMS_BYTES`."""
    try:
        with path.open("rb") as handle:
            data = handle.read(MAX_PARAMS_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such plant parameter file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, not a plant parameter file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
    if len(data) > MAX_PARAMS_BYTES:
        raise ConfigError(
            f"{path}: larger than {MAX_PARAMS_BYTES >> 10} kB: not a plant parameter file"
        )
    try:
        return tomllib.loads(data.decode("utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a TOML text file (not UTF-8)") from None
    except RecursionError:
        raise ConfigError(f"{path}: nested too deeply: not a plant parameter file") from None


def _merge(base: PlantParams, user: Mapping[str, object], source: str) -> PlantParams:
    values = base.as_dict()
    for section, keys in user.items():
        if section not in values:
            raise ConfigError(f"{source}: unknown section [{section}] (known: {', '.join(values)})")
        if not isinstance(keys, Mapping):
            raise ConfigError(f"{source}: {section} must be a table of parameters")
        for key, value in keys.items():
            dotted = f"{section}.{key}"
            if key not in values[section]:
                raise ConfigError(f"{source}: unknown parameter {dotted}")
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"{source}: {dotted} = {value!r}: must be a number")
            value = float(value)
            if not math.isfinite(value):
                raise ConfigError(f"{source}: {dotted} = {value}: must be finite")
            problem = RANGES.get(dotted, POSITIVE).violation(value)
            if problem:
                raise ConfigError(f"{source}: {dotted} = {value:g}: {problem}")
            values[section][key] = value
    params = PlantParams(values, source)
    for small, large in ORDERED:
        if not params[small] < params[large]:
            raise ConfigError(
                f"{source}: {small} = {params[small]:g} must be < {large} = {params[large]:g}"
            )
    return params


def _shipped() -> PlantParams:
    raw = _read_toml(DEFAULT_PARAMS_PATH)
    skeleton = {section: {key: 1.0 for key in keys} for section, keys in raw.items()}
    return _merge(PlantParams(skeleton, str(DEFAULT_PARAMS_PATH)), raw, str(DEFAULT_PARAMS_PATH))


def load_params(
    path: str | Path | None = None, overrides: Mapping[str, float] | None = None
) -> PlantParams:
    """The shipped parameters, overridden by any subset from ``path`` and then ``overrides``.

    Raises :class:`~rig.errors.ConfigError` naming the file and key for an unknown
    section or key, a non-number, or a value out of its range.
    """
    params = _shipped()
    if path is not None:
        path = Path(path)
        params = _merge(params, _read_toml(path), str(path))
    if overrides:
        params = params.replace(overrides)
    return params
