"""The fault plan of ``rig campaign --faults FILE``: experiments with scheduled faults.

FILE is TOML: one ``[[experiment]]`` table per experiment, with ``preset`` (a preset
name), ``faults`` (a list of ``rig tcu --fault`` SPECs, empty for a healthy run) and
optionally ``repeat`` (run it this many times, seeds advancing), e.g.::

    [[experiment]]
    preset = "combined"
    faults = ["leak:onset=10,magnitude=2"]

    [[experiment]]
    preset = "apc-step"
    faults = []
    repeat = 4
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import tomllib

from rig.errors import ConfigError
from rig.faults import FaultClass, FaultSpec, parse_spec
from rig.profiles import PRESETS
from rig.vocab import Clock

#: A fault plan larger than this is refused unread.
MAX_PLAN_BYTES = 1 << 20
#: Bus faults that leave a lockstep step unanswered (the sender then stops the experiment).
UNANSWERED = ("drop", "corrupt", "delay")


@dataclass(frozen=True)
class FaultExperiment:
    """One experiment of a fault plan."""

    preset: str
    faults: tuple[FaultSpec, ...]

    @property
    def name(self) -> str:
        kinds = "-".join(spec.kind for spec in self.faults) or "healthy"
        return f"{self.preset}-{kinds}"


def load_fault_plan(path: str | Path, clock: Clock = Clock.LOCKSTEP) -> list[FaultExperiment]:
    """The experiments of the plan at ``path``; a bad plan raises :class:`ConfigError` naming it.

    In lockstep, bus faults that leave steps unanswered (``drop``, ``corrupt``,
    ``delay``) are refused: the sender requires every answer. Run them with
    ``--clock realtime``.
    """
    path = Path(path)
    try:
        with path.open("rb") as handle:
            data = handle.read(MAX_PLAN_BYTES + 1)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the fault plan: {exc.strerror}") from None
    if len(data) > MAX_PLAN_BYTES:
        raise ConfigError(f"{path}: larger than 1 MB: not a fault plan")
    try:
        document = tomllib.loads(data.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not a TOML fault plan: {exc}") from None
    tables = document.get("experiment")
    if not isinstance(tables, list) or not tables or set(document) != {"experiment"}:
        raise ConfigError(f"{path}: needs [[experiment]] tables and nothing else")
    plan: list[FaultExperiment] = []
    for number, table in enumerate(tables, 1):
        where = f"{path}: experiment {number}"
        if not isinstance(table, dict) or not set(table) <= {"preset", "faults", "repeat"}:
            raise ConfigError(f"{where}: keys are preset, faults and repeat")
        preset = table.get("preset")
        if preset not in PRESETS:
            raise ConfigError(f"{where}: preset {preset!r} unknown (known: {', '.join(PRESETS)})")
        texts = table.get("faults", [])
        if not isinstance(texts, list) or not all(isinstance(t, str) for t in texts):
            raise ConfigError(f"{where}: faults must be a list of SPEC strings")
        try:
            specs = tuple(parse_spec(text) for text in texts)
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None
        if clock == Clock.LOCKSTEP:
            for spec in specs:
                if spec.definition.fault_class is FaultClass.BUS and spec.kind in UNANSWERED:
                    raise ConfigError(
                        f"{where}: bus fault {spec.kind} leaves lockstep steps unanswered; "
                        "use --clock realtime"
                    )
        repeat = table.get("repeat", 1)
        if isinstance(repeat, bool) or not isinstance(repeat, int) or repeat < 1:
            raise ConfigError(f"{where}: repeat must be a positive integer")
        plan.extend(FaultExperiment(preset, specs) for _ in range(repeat))
    return plan
