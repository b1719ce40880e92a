"""The :class:`Profile` container and the 10 ms time grid every profile lives on."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rig.errors import ProfileError
from rig.vocab import STEP_S, RecordKind

#: Nyquist frequency of the 10 ms grid, in Hz.
NYQUIST = 0.5 / STEP_S
#: Duty resolution of ``HIL_DutyCmd`` (the CAN matrix), in %.
DUTY_RESOLUTION = 0.01
#: Duty limits, in %.
DUTY_MIN, DUTY_MAX = 0.0, 100.0


def quantise_duty(duty: np.ndarray) -> np.ndarray:
    """Round duties to the CAN matrix's 0.01 % steps.

    Values are formed as ``k * 0.01``, the same float the codec decodes, so
    an offline run and a run over the bus see bit-identical inputs.
    """
    return np.rint(np.asarray(duty, dtype=float) / DUTY_RESOLUTION) * DUTY_RESOLUTION


def time_grid(duration: float) -> np.ndarray:
    """Sample times ``0, STEP_S, 2 STEP_S, ...`` covering ``duration`` seconds (end excluded)."""
    return np.arange(n_samples(duration)) * STEP_S


def n_samples(duration: float) -> int:
    """Number of 10 ms samples in ``duration`` seconds (at least 2)."""
    if not np.isfinite(duration) or duration < 2 * STEP_S:
        raise ProfileError(f"duration must be at least {2 * STEP_S:g} s, got {duration:g}")
    return round(float(duration) / STEP_S)


@dataclass
class Profile:
    """Duty trajectories for the two solenoids on the 10 ms grid.

    ``t`` (s), ``pcsv_duty`` and ``sol_duty`` (%) are float arrays of equal
    length; ``meta`` is JSON-serialisable and records how the profile was
    built (``type``, ``parameters``, ``seed``, ``duration``, ``dt``; presets
    add ``preset`` and ``kind`` in ``mpc``, ``apc``, ``combined``).
    """

    t: np.ndarray
    pcsv_duty: np.ndarray
    sol_duty: np.ndarray
    name: str
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.t)
        if len(self.pcsv_duty) != n or len(self.sol_duty) != n:
            raise ProfileError(
                f"profile {self.name!r}: t, pcsv_duty and sol_duty differ in length "
                f"({n}, {len(self.pcsv_duty)}, {len(self.sol_duty)})"
            )
        for label, duty in (("pcsv_duty", self.pcsv_duty), ("sol_duty", self.sol_duty)):
            if not np.all(np.isfinite(duty)) or duty.min() < DUTY_MIN or duty.max() > DUTY_MAX:
                raise ProfileError(f"profile {self.name!r}: {label} leaves 0-100 %")

    def __len__(self) -> int:
        return len(self.t)

    @property
    def duration(self) -> float:
        """Length in seconds (number of samples times :data:`rig.vocab.STEP_S`)."""
        return len(self.t) * STEP_S

    @property
    def kind(self) -> RecordKind | None:
        """What a preset excites (``mpc``, ``apc`` or ``combined``), else ``None``."""
        kind = self.meta.get("kind")
        return None if kind is None else RecordKind(kind)
