"""The suite's signal families: profile generators with their own seeds, held out from training.

Every family is a :class:`Family`: a name, a base seed and a generator
``make(duration, seed) -> Profile``. A family's seed in a suite run is its
base seed plus the run's seed. **These seeds are never used for training or
selection:** :func:`check_seeds` refuses any that equals the seed of a preset
(training sets, the APRBS ones among them, and validations, :data:`rig.profiles.PRESETS`),
and :func:`rig.suite.run_suite` calls it before it simulates anything.

Duties stay inside the presets' working ranges (PCSV 10-30 %, SOL 20-100 %) and
are rounded to the CAN matrix's 0.01 % steps, like every profile.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from rig.errors import ConfigError
from rig.profiles import PCSV_HOLD, PCSV_RANGE, PRESETS, SOL_HOLD, SOL_RANGE, Profile
from rig.profiles.aprbs import aprbs_profile
from rig.profiles.profile import n_samples, quantise_duty, time_grid
from rig.vocab import STEP_S, RecordKind

#: Chirps sweep log-uniformly over this band (Hz).
CHIRP_BAND = (0.1, 10.0)
#: Default length of one family's record (s).
DURATION_S = 30.0
#: Slow random walk: increment RMS per 10 ms step, as a share of the duty range.
WALK_STEP = 0.012
#: Shift-like profiles (SOL duty %): fill pulse, kiss-point fill hold, torque-phase target, release.
FILL_PULSE = (95.0, 100.0)
FILL_HOLD = (50.0, 60.0)
TORQUE_HOLD = (70.0, 100.0)
RELEASE = 20.0


@dataclass(frozen=True)
class Family:
    """A suite family: ``make(duration_s, seed)`` gives its profile; ``seed`` is the base seed."""

    name: str
    description: str
    seed: int
    kind: str
    make: Callable[[float, int], Profile]

    def profile(self, duration: float = DURATION_S, run_seed: int = 0) -> Profile:
        """The family's profile at seed ``seed + run_seed`` (checked against training seeds)."""
        seed = self.seed + run_seed
        check_seeds([(self.name, seed)])
        profile = self.make(duration, seed)
        profile.meta.update(suite_family=self.name, seed=seed)
        return profile


def training_seeds() -> dict[int, str]:
    """``{seed: preset}`` of every seed used for training or selection."""
    return {p.seed: name for name, p in PRESETS.items() if p.seed is not None}


def check_seeds(seeds: Iterable[tuple[str, int]]) -> None:
    """Refuse (:class:`ConfigError`) a suite seed that trains or selects a model, or is negative."""
    reserved = training_seeds()
    for name, seed in seeds:
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ConfigError(
                f"suite family {name}: seed must be a non-negative integer, got {seed!r}"
            )
        if seed in reserved:
            raise ConfigError(
                f"suite family {name}: seed {seed} is the seed of training/selection preset "
                f"{reserved[seed]}; the suite holds its seeds out of training"
            )


def _profile(name: str, pcsv: np.ndarray, sol: np.ndarray, seed: int, parameters: dict) -> Profile:
    return Profile(
        t=time_grid(len(pcsv) * STEP_S),
        pcsv_duty=quantise_duty(pcsv),
        sol_duty=quantise_duty(sol),
        name=name,
        meta={
            "type": name,
            "seed": seed,
            "dt": STEP_S,
            "parameters": parameters,
            "duration": round(len(pcsv) * STEP_S, 10),
        },
    )


def _span(unit: np.ndarray, bounds: tuple[float, float]) -> np.ndarray:
    return bounds[0] + (bounds[1] - bounds[0]) * unit


def chirp_unit(n: int, phase0: float, band: tuple[float, float] = CHIRP_BAND) -> np.ndarray:
    """Log sweep ``band[0] -> band[1]`` Hz over ``n`` steps, ``0.5 - 0.5 cos(phase + phase0)``."""
    f0, f1 = band
    duration = n * STEP_S
    t = np.arange(n) * STEP_S
    k = math.log(f1 / f0)
    phase = 2 * np.pi * f0 * duration / k * (np.exp(k * t / duration) - 1.0)
    return 0.5 - 0.5 * np.cos(phase + phase0)


def _chirp(which: str) -> Callable[[float, int], Profile]:
    def make(duration: float, seed: int) -> Profile:
        n = n_samples(duration)
        rng = np.random.default_rng(seed)
        phases = rng.uniform(0.0, 2 * np.pi, size=2)
        pcsv = np.full(n, PCSV_HOLD)
        sol = np.full(n, SOL_HOLD)
        if which in ("pcsv", "both"):
            pcsv = _span(chirp_unit(n, phases[0]), PCSV_RANGE)
        if which in ("sol", "both"):
            sol = _span(chirp_unit(n, phases[1]), SOL_RANGE)
        if which == "both":  # PCSV sweeps down while SOL sweeps up: every pairing of rates
            pcsv = pcsv[::-1].copy()
        return _profile(f"chirp-{which}", pcsv, sol, seed, {"band": list(CHIRP_BAND)})

    return make


def _aprbs(duration: float, seed: int) -> Profile:
    return aprbs_profile(
        duration, seed, name="aprbs", pcsv_range=PCSV_RANGE, sol_range=SOL_RANGE, mix=(1, 0, 0)
    )


def preset_profile(name: str) -> Profile:
    """The preset ``name`` as the campaign sends it (``rig.profiles.build_profile``)."""
    from rig.profiles import build_profile

    return build_profile(name)


def _multisine(duration: float, seed: int) -> Profile:
    from rig.profiles import TYPES, build_profile

    n = n_samples(duration)
    lo, hi = TYPES["multisine"].options["band"]
    bins = min(n // 2 - 1, int(hi * n * STEP_S)) - max(1, math.ceil(lo * n * STEP_S)) + 1
    profile = build_profile(
        "multisine",
        duration=duration,
        seed=seed,
        pcsv_range=PCSV_RANGE,
        sol_range=SOL_RANGE,
        n_sines=min(TYPES["multisine"].options["n_sines"], bins),
    )
    profile.name = "multisine"
    return profile


def _walk(duration: float, seed: int) -> Profile:
    n = n_samples(duration)
    rng = np.random.default_rng(seed)
    units = []
    for _ in range(2):
        x = rng.uniform() + np.cumsum(rng.normal(0.0, WALK_STEP, n))
        units.append(np.abs((x + 1.0) % 2.0 - 1.0))  # reflected into 0..1
    return _profile(
        "walk",
        _span(units[0], PCSV_RANGE),
        _span(units[1], SOL_RANGE),
        seed,
        {"step": WALK_STEP},
    )


def line_pressure_rule(sol: np.ndarray, margin: float) -> np.ndarray:
    """PCSV duty for a clutch demand: more line pressure (lower PCSV) the higher the SOL duty.

    The demand is the SOL duty's share of its range plus a torque ``margin``; it maps
    linearly onto PCSV 30 % (lowest line pressure) down to 10 % (highest).
    """
    demand = np.clip((sol - SOL_RANGE[0]) / (SOL_RANGE[1] - SOL_RANGE[0]) + margin, 0.0, 1.0)
    return PCSV_RANGE[1] - (PCSV_RANGE[1] - PCSV_RANGE[0]) * demand


def _shift(duration: float, seed: int) -> Profile:
    """Repeated shifts: rest at release, fill pulse, fill hold, torque-phase ramp, hold, release."""
    n = n_samples(duration)
    rng = np.random.default_rng(seed)
    sol: list[np.ndarray] = []
    pcsv: list[np.ndarray] = []
    total = 0

    def steps(lo: float, hi: float) -> int:
        return max(2, round(rng.uniform(lo, hi) / STEP_S))

    while total < n:
        margin = rng.uniform(0.0, 0.25)
        kiss = rng.uniform(*FILL_HOLD)
        target = rng.uniform(*TORQUE_HOLD)
        parts = [
            np.full(steps(0.5, 1.5), RELEASE),  # released
            np.full(steps(0.05, 0.15), rng.uniform(*FILL_PULSE)),  # fill pulse
            np.full(steps(0.1, 0.3), kiss),  # fill hold at the kiss point
            np.linspace(kiss, target, steps(0.2, 0.8)),  # torque phase
            np.full(steps(0.5, 1.5), target),  # hold
            np.linspace(target, RELEASE, steps(0.05, 0.3)),  # release
        ]
        shift = np.concatenate(parts)
        sol.append(shift)
        pcsv.append(line_pressure_rule(shift, margin))
        total += len(shift)
    return _profile(
        "shift",
        np.concatenate(pcsv)[:n],
        np.concatenate(sol)[:n],
        seed,
        {"release": RELEASE, "fill_pulse": list(FILL_PULSE), "fill_hold": list(FILL_HOLD)},
    )


FAMILIES: dict[str, Family] = {
    f.name: f
    for f in (
        Family(
            "aprbs",
            "APRBS on both duties, dwells 20 ms-2 s",
            1101,
            RecordKind.COMBINED,
            _aprbs,
        ),
        Family(
            "chirp-pcsv",
            "PCSV chirp 0.1-10 Hz over 10-30 %, SOL held at 100 % (the MPC hold)",
            1201,
            RecordKind.MPC,
            _chirp("pcsv"),
        ),
        Family(
            "chirp-sol",
            "SOL chirp 0.1-10 Hz over 20-100 %, PCSV held at 10 % (the APC hold)",
            1301,
            RecordKind.APC,
            _chirp("sol"),
        ),
        Family(
            "chirp-both",
            "PCSV chirp 10-0.1 Hz and SOL chirp 0.1-10 Hz at once",
            1401,
            RecordKind.COMBINED,
            _chirp("both"),
        ),
        Family(
            "shift",
            "shift-like: fill pulse, fill hold, torque-phase ramp, hold, release; PCSV by a "
            "line-pressure rule",
            1501,
            RecordKind.COMBINED,
            _shift,
        ),
        Family(
            "walk",
            "slow random walk on both duties",
            1601,
            RecordKind.COMBINED,
            _walk,
        ),
        Family(
            "multisine",
            "the paper's 50-sine multisine on both duties at suite seeds",
            1701,
            RecordKind.COMBINED,
            _multisine,
        ),
    )
}


def resolve(families: Iterable[str | Family] | None) -> list[Family]:
    """Family objects for names (or families); ``None``: every family in :data:`FAMILIES`."""
    if families is None:
        return list(FAMILIES.values())
    out = []
    for item in families:
        if isinstance(item, Family):
            out.append(item)
        elif item in FAMILIES:
            out.append(FAMILIES[item])
        else:
            raise ConfigError(f"unknown suite family {item!r} (families: {', '.join(FAMILIES)})")
    if not out:
        raise ConfigError("no suite family given")
    return out
