"""Units drawn from the production tolerance band (docs/plant.md, "Production tolerance band").

A unit is the shipped parameter set with every toleranced parameter drawn
uniformly within its band around the shipped value: coil resistances, spring
preloads and orifice diameters within +-8 %, entrained air 0.2-2 %. Unit 0 is
the shipped (nominal) unit; unit ``i >= 1`` is drawn from
``numpy.random.SeedSequence(UNIT_SEED, spawn_key=(i,))``, so a unit is the same
whatever other units are drawn with it. Each unit is written as a
``--plant-params`` TOML that ``rig tcu`` and ``rig simulate`` accept.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import numpy as np

from rig.errors import ConfigError
from rig.plant import PlantParams, load_params

#: Root entropy of every unit draw (unit i: spawn key (i,)).
UNIT_SEED = 20121
#: Relative half-width of the band on coil resistances, spring preloads and orifice diameters.
RELATIVE_BAND = 0.08
RELATIVE: tuple[str, ...] = (
    # coil resistances
    "mpc.pcsv_coil_resistance_ohm",
    "apc.sol_coil_resistance_ohm",
    # spring preloads
    "mpc.poppet_spring_preload_n",
    "mpc.regulator_spring_preload_n",
    "mpc.feed_valve_spring_preload_n",
    "apc.ball_spring_preload_n",
    "apc.feedback_valve_spring_preload_n",
    "apc.return_spring_preload_n",
    # orifice diameters
    "mpc.pilot_feed_orifice_mm",
    "apc.signal_supply_orifice_mm",
    "apc.signal_exhaust_orifice_mm",
    "apc.disengaging_feed_orifice_mm",
    "apc.vent_orifice_mm",
)
#: Parameters drawn over an absolute interval.
ABSOLUTE: MappingProxyType = MappingProxyType({"oil.entrained_air_percent": (0.2, 2.0)})


@dataclass(frozen=True)
class Unit:
    """One actuator: its index, its overrides of the shipped parameters and the validated set."""

    index: int
    overrides: MappingProxyType
    params: PlantParams

    @property
    def name(self) -> str:
        return "default" if self.index == 0 else f"unit-{self.index:02d}"


def band(nominal: PlantParams | None = None) -> dict[str, tuple[float, float]]:
    """``{"section.key": (lo, hi)}``: the interval each toleranced parameter is drawn from."""
    nominal = nominal or load_params()
    out = {
        key: (nominal[key] * (1 - RELATIVE_BAND), nominal[key] * (1 + RELATIVE_BAND))
        for key in RELATIVE
    }
    out.update(ABSOLUTE)
    return out


def draw_unit(index: int) -> Unit:
    """Unit ``index``: 0 the shipped unit, ``i >= 1`` drawn from the band (reproducibly).

    The draws go through :func:`rig.plant.load_params`, so a unit is inside every
    documented range (a :class:`~rig.errors.ConfigError` otherwise).
    """
    if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or index < 0:
        raise ConfigError(f"unit index must be a non-negative integer, got {index!r}")
    nominal = load_params()
    if index == 0:
        return Unit(0, MappingProxyType({}), nominal)
    rng = np.random.default_rng(np.random.SeedSequence(UNIT_SEED, spawn_key=(int(index),)))
    overrides = {
        key: float(np.round(rng.uniform(lo, hi), 6)) for key, (lo, hi) in band(nominal).items()
    }
    params = nominal.replace(overrides, source=f"unit {index}")
    return Unit(int(index), MappingProxyType(overrides), params)


def unit_toml(unit: Unit) -> str:
    """The unit as a ``--plant-params`` file: only its overrides, section by section."""
    lines = [
        f"# {unit.name}: drawn from the production tolerance band (docs/plant.md),",
        f"# numpy SeedSequence({UNIT_SEED}, spawn_key=({unit.index},)); rig.suite.units.draw_unit",
    ]
    sections: dict[str, list[str]] = {}
    for dotted, value in unit.overrides.items():
        section, _, key = dotted.partition(".")
        sections.setdefault(section, []).append(f"{key} = {value!r}")
    for section, entries in sections.items():
        lines += ["", f"[{section}]", *entries]
    return "\n".join(lines) + "\n"


def write_unit(unit: Unit, path: str | Path) -> Path:
    """Write :func:`unit_toml` to ``path`` through a temporary (an old file stays until then)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as handle:
            handle.write(unit_toml(unit))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
