"""The fault catalogue and the ``--fault`` SPEC syntax.

A fault is one :class:`FaultKind` with an onset, a magnitude, a ramp and an
optional duration (:class:`FaultSpec`). SPEC is ``KIND[:key=value,...]`` with the
keys ``onset`` (s of plant time; from the TCU's start for ``rig tcu --fault``,
from receipt for ``HIL_FaultCmd``), ``magnitude`` (the kind's unit, default its
documented *significant* magnitude), ``ramp`` (s from onset to full magnitude;
0 is a step) and ``duration`` (s the fault lasts; 0 is for good), e.g.
``leak:onset=5,magnitude=2,ramp=1``. docs/faults.md describes every kind.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from enum import Enum

from rig.errors import ConfigError


class FaultClass(str, Enum):
    """What a fault acts on; the diagnosis isolates these three."""

    ACTUATOR = "actuator"
    SENSOR = "sensor"
    BUS = "bus"

    def __str__(self) -> str:
        return self.value


#: ``HIL_FaultCmd.Fault_Code`` that clears every fault (active or scheduled).
CLEAR_ALL = 0


@dataclass(frozen=True)
class FaultKind:
    """One kind of fault: its code on the bus, class, unit, magnitudes and what it changes.

    ``parameter`` (physical faults) is the plant parameter scaled by the
    magnitude, a factor; ``fixed`` kinds ignore the magnitude (``open``, ``stuck``,
    ``dropout``). ``significant`` is the documented magnitude the detection bar
    applies to; ``limits`` bounds what is accepted.
    """

    name: str
    code: int
    fault_class: FaultClass
    unit: str
    significant: float
    limits: tuple[float, float]
    parameter: str | None = None
    fixed: bool = False
    description: str = ""


_SOL_OPEN_FACTOR = 30.0  # see docs/faults.md: the largest factor the kernel's RK4 step is stable at

KINDS: tuple[FaultKind, ...] = (
    FaultKind(
        "leak",
        1,
        FaultClass.ACTUATOR,
        "x",
        2.0,
        (0.0, 50.0),
        "apc.engaging_leakage_cm3_s_per_bar",
        description="clutch seal leakage",
    ),
    FaultKind(
        "pump_wear",
        2,
        FaultClass.ACTUATOR,
        "x",
        10.0,
        (0.0, 100.0),
        "pump.leakage_cm3_s_per_bar",
        description="pump wear: internal leakage",
    ),
    FaultKind(
        "pcsv_stick",
        3,
        FaultClass.ACTUATOR,
        "x",
        20.0,
        (0.0, 200.0),
        "mpc.regulator_friction_n",
        description="sticking PCSV regulator spool (friction)",
    ),
    FaultKind(
        "fbv_stick",
        4,
        FaultClass.ACTUATOR,
        "x",
        20.0,
        (0.0, 200.0),
        "apc.feedback_valve_friction_n",
        description="sticking pressure-feedback valve (friction)",
    ),
    FaultKind(
        "sol_resistance",
        5,
        FaultClass.ACTUATOR,
        "x",
        1.3,
        (0.1, 10.0),
        "apc.sol_coil_resistance_ohm",
        description="SOL coil resistance rise",
    ),
    FaultKind(
        "sol_open",
        6,
        FaultClass.ACTUATOR,
        "",
        _SOL_OPEN_FACTOR,
        (0.0, math.inf),
        "apc.sol_coil_resistance_ohm",
        fixed=True,
        description="SOL coil open circuit",
    ),
    FaultKind(
        "spring_weak",
        7,
        FaultClass.ACTUATOR,
        "x",
        0.7,
        (0.0, 1.0),
        "apc.return_spring_preload_n",
        description="weakened clutch return spring (preload)",
    ),
    FaultKind(
        "air",
        8,
        FaultClass.ACTUATOR,
        "x",
        8.0,
        (0.0, 20.0),
        "oil.entrained_air_percent",
        description="more entrained air",
    ),
    FaultKind(
        "offset",
        9,
        FaultClass.SENSOR,
        "bar",
        0.3,
        (-10.0, 10.0),
        description="P_Eff transducer offset",
    ),
    FaultKind(
        "gain", 10, FaultClass.SENSOR, "x", 1.1, (0.0, 10.0), description="P_Eff transducer gain"
    ),
    FaultKind(
        "drift",
        11,
        FaultClass.SENSOR,
        "bar/s",
        0.5,
        (-10.0, 10.0),
        description="P_Eff transducer drift (offset growing linearly from onset)",
    ),
    FaultKind(
        "stuck",
        12,
        FaultClass.SENSOR,
        "",
        0.0,
        (0.0, math.inf),
        fixed=True,
        description="P_Eff stuck at its value at onset",
    ),
    FaultKind(
        "noise",
        13,
        FaultClass.SENSOR,
        "bar rms",
        0.3,
        (0.0, 5.0),
        description="P_Eff noise burst (white, added)",
    ),
    FaultKind(
        "dropout",
        14,
        FaultClass.SENSOR,
        "",
        0.0,
        (0.0, math.inf),
        fixed=True,
        description="P_Eff dropout: the transducer reads 0 bar (open wire)",
    ),
    FaultKind(
        "drop",
        15,
        FaultClass.BUS,
        "p",
        0.2,
        (0.0, 1.0),
        description="TCU_Pressure frames dropped, each with probability magnitude",
    ),
    FaultKind(
        "corrupt",
        16,
        FaultClass.BUS,
        "p",
        0.2,
        (0.0, 1.0),
        description="TCU_Pressure frames sent with a bad CRC, each with probability magnitude",
    ),
    FaultKind(
        "delay",
        17,
        FaultClass.BUS,
        "steps",
        3.0,
        (1.0, 100.0),
        description="TCU_Pressure frames held back magnitude steps (sent in order, late)",
    ),
    FaultKind(
        "repeat",
        18,
        FaultClass.BUS,
        "p",
        0.2,
        (0.0, 1.0),
        description="TCU_Pressure frames sent twice, each with probability magnitude",
    ),
)

BY_NAME = {kind.name: kind for kind in KINDS}
BY_CODE = {kind.code: kind for kind in KINDS}
SPEC_KEYS = ("onset", "magnitude", "ramp", "duration")


@dataclass(frozen=True)
class FaultSpec:
    """One fault to inject: ``kind`` from ``onset`` s, ramping over ``ramp`` s to ``magnitude``.

    ``duration`` 0 means for good. Times are plant time (steps of ``STEP_S``).
    """

    kind: str
    onset: float = 0.0
    magnitude: float | None = None
    ramp: float = 0.0
    duration: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in BY_NAME:
            raise ConfigError(f"fault {self.kind!r}: unknown kind (known: {', '.join(BY_NAME)})")
        kind = BY_NAME[self.kind]
        for key in ("onset", "ramp", "duration"):
            value = getattr(self, key)
            if not 0.0 <= value < math.inf:
                raise ConfigError(f"fault {self.kind}: {key}={value:g}: must be >= 0 s and finite")
        if self.magnitude is not None and not kind.fixed:
            lo, hi = kind.limits
            if not lo <= self.magnitude <= hi:
                raise ConfigError(
                    f"fault {self.kind}: magnitude={self.magnitude:g}: must be within "
                    f"{lo:g}..{hi:g} {kind.unit}".rstrip()
                )

    @property
    def definition(self) -> FaultKind:
        return BY_NAME[self.kind]

    @property
    def value(self) -> float:
        """The magnitude in force (the kind's significant one when none was given)."""
        kind = self.definition
        if kind.fixed or self.magnitude is None:
            return kind.significant
        return self.magnitude

    def as_dict(self) -> dict[str, object]:
        out = asdict(self)
        out["magnitude"] = self.value
        out["fault_class"] = str(self.definition.fault_class)
        return out

    def __str__(self) -> str:
        return (
            f"{self.kind}:onset={self.onset:g},magnitude={self.value:g},ramp={self.ramp:g},"
            f"duration={self.duration:g}"
        )


def parse_spec(text: str) -> FaultSpec:
    """``KIND[:key=value,...]`` -> :class:`FaultSpec`; a bad SPEC raises :class:`ConfigError`."""
    kind, _, rest = text.strip().partition(":")
    values: dict[str, float] = {}
    for item in filter(None, (part.strip() for part in rest.split(","))):
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or key not in SPEC_KEYS:
            raise ConfigError(
                f"fault {text!r}: {item!r} is not key=value with a key of {', '.join(SPEC_KEYS)}"
            )
        try:
            number = float(raw)
        except ValueError:
            raise ConfigError(f"fault {text!r}: {key}={raw!r} is not a number") from None
        if not math.isfinite(number):
            raise ConfigError(f"fault {text!r}: {key}={raw!r} must be finite")
        values[key] = number
    return FaultSpec(kind=kind.strip(), **values)
