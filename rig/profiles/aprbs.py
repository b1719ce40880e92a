"""APRBS excitation: amplitude-modulated pseudo-random binary sequences on the 10 ms grid.

An APRBS holds a level for a random dwell time, then jumps to a new level drawn
uniformly over the duty range: unlike the paper's multisines it visits every
duty and every dwell from a few steps (the actuator's fast modes) to seconds
(its steady states). Dwell times are drawn log-uniformly (the default, equal
share per decade) or uniformly from ``dwell`` = (LO, HI) seconds, rounded to
10 ms steps; only the last dwell can be shorter, cut by the end of the record.
Optionally the record is split into ``segment``-second segments, each an
APRBS, a multisine (:func:`rig.profiles.multisine.multisine`, 0.05-10 Hz) or a
ramp between two random levels, drawn with the shares ``mix`` = (APRBS,
multisine, ramp).

:func:`waveform` has the signature of ``rig.profiles.builder.WAVEFORMS``;
:func:`aprbs_profile` builds a :class:`~rig.profiles.Profile` the way
``build_profile`` builds its random types (one generator seeded by ``seed``,
PCSV drawn before SOL, duties rounded to the CAN matrix's 0.01 % steps), so
the two give the same profile once the type is registered there.

>>> p = aprbs_profile(duration=10, seed=3, pcsv_range=(10, 30), sol_range=(20, 100))
>>> len(p), p.meta["type"], p.meta["seed"]
(1000, 'aprbs', 3)
"""

from __future__ import annotations

import math
from types import MappingProxyType
from typing import Any

import numpy as np

from rig.errors import ProfileError
from rig.profiles import multisine
from rig.profiles.presets import PCSV_HOLD, PCSV_RANGE, SOL_HOLD
from rig.profiles.profile import (
    DUTY_MAX,
    DUTY_MIN,
    Profile,
    n_samples,
    quantise_duty,
    time_grid,
)
from rig.vocab import STEP_S

TYPE_NAME = "aprbs"
#: Shortest and longest dwell (s): two TCU steps up to the slowest settling of the clutch.
DWELL_S = (0.02, 2.0)
DWELL_DISTRIBUTIONS = ("log", "uniform")
#: Segment kinds, in the order of the ``mix`` shares.
SEGMENT_KINDS = ("aprbs", "multisine", "ramp")
#: Multisine segments: this many sines in this band (Hz), random phases.
SEGMENT_SINES = 20
SEGMENT_BAND = (0.05, 10.0)
#: The options of the ``aprbs`` type with their defaults (for ``rig.profiles.builder.TYPES``).
OPTIONS: MappingProxyType = MappingProxyType(
    {"dwell": DWELL_S, "dwell_dist": "log", "mix": (1.0, 0.0, 0.0), "segment": 10.0, "rest": 0.0}
)
DESCRIPTION = (
    "APRBS: random levels over the range held for random dwells in DWELL s "
    "(log-uniform), optionally mixed with multisine and ramp segments, after REST s at "
    "the ranges' low ends"
)
DURATION = 120.0


def check_options(opts: dict[str, Any]) -> None:
    """Validate (and normalise in place) the ``aprbs`` options; :class:`ProfileError` if bad."""
    try:
        lo, hi = (float(v) for v in opts["dwell"])
    except (TypeError, ValueError):
        raise ProfileError(f"dwell must be a (LO, HI) pair in s, got {opts['dwell']!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)) or not STEP_S <= lo <= hi:
        raise ProfileError(f"dwell {lo:g}:{hi:g} s: need {STEP_S:g} <= LO <= HI, both finite")
    opts["dwell"] = (lo, hi)
    if opts["dwell_dist"] not in DWELL_DISTRIBUTIONS:
        raise ProfileError(
            f"dwell_dist must be one of {', '.join(DWELL_DISTRIBUTIONS)}, "
            f"got {opts['dwell_dist']!r}"
        )
    try:
        mix = tuple(float(v) for v in opts["mix"])
    except (TypeError, ValueError):
        raise ProfileError(f"mix must be three shares A:M:R, got {opts['mix']!r}") from None
    if len(mix) != len(SEGMENT_KINDS) or not all(math.isfinite(v) and v >= 0 for v in mix):
        raise ProfileError(
            f"mix must be three non-negative shares ({', '.join(SEGMENT_KINDS)}), "
            f"got {opts['mix']!r}"
        )
    if sum(mix) <= 0:
        raise ProfileError("mix: at least one share must be positive")
    opts["mix"] = mix
    segment = opts["segment"]
    try:
        segment = float(segment)
    except (TypeError, ValueError):
        raise ProfileError(f"segment must be a number of seconds, got {segment!r}") from None
    if not math.isfinite(segment) or segment < 2 * STEP_S:
        raise ProfileError(f"segment must be at least {2 * STEP_S:g} s, got {segment:g}")
    opts["segment"] = segment
    try:
        rest = float(opts["rest"])
    except (TypeError, ValueError):
        raise ProfileError(f"rest must be a number of seconds, got {opts['rest']!r}") from None
    if not math.isfinite(rest) or rest < 0:
        raise ProfileError(f"rest must be a non-negative number of seconds, got {rest:g}")
    opts["rest"] = rest


def dwell_steps(
    n: int, rng: np.random.Generator, dwell: tuple[float, float], distribution: str = "log"
) -> np.ndarray:
    """Dwell lengths in steps, each in ``dwell`` (rounded to 10 ms), summing to ``n``.

    Only the last one may be shorter than ``dwell[0]``: the end of the record cuts it.
    """
    lo = max(1, round(dwell[0] / STEP_S))
    hi = max(lo, round(dwell[1] / STEP_S))
    lengths: list[int] = []
    total = 0
    while total < n:
        if distribution == "log":
            draw = math.exp(rng.uniform(math.log(lo), math.log(hi + 1)))
            steps = min(hi, max(lo, int(draw)))
        else:
            steps = int(rng.integers(lo, hi + 1))
        steps = min(steps, n - total)
        lengths.append(steps)
        total += steps
    return np.array(lengths, dtype=int)


def aprbs(
    n: int, rng: np.random.Generator, dwell: tuple[float, float], distribution: str = "log"
) -> np.ndarray:
    """``n`` samples of levels uniform in 0..1, each held one drawn dwell."""
    lengths = dwell_steps(n, rng, dwell, distribution)
    levels = rng.uniform(0.0, 1.0, size=len(lengths))
    return np.repeat(levels, lengths)


def _segment_multisine(n: int, rng: np.random.Generator) -> np.ndarray:
    duration = n * STEP_S
    band = (max(SEGMENT_BAND[0], 1.0 / duration), SEGMENT_BAND[1])
    bins = math.floor(band[1] * duration) - math.ceil(band[0] * duration) + 1
    n_sines = min(SEGMENT_SINES, bins)
    if n_sines < 1:  # too short to hold one sine of the band: a held level instead
        return np.full(n, rng.uniform())
    x, _ = multisine.multisine(n, rng, n_sines, band, "log", "random")
    return 0.5 * (x + 1.0)


def waveform(n: int, rng: np.random.Generator, opts: dict[str, Any]) -> tuple[np.ndarray, dict]:
    """The unit waveform (0..1) of ``n`` samples and its metadata (segment kinds if mixed):
    ``opts["rest"]`` seconds at 0, then the sequence."""
    # The lead-in at rest: every experiment starts from the plant at rest, and cold oil may
    # never bring the clutch back there once filled, so a record must hold that start.
    n_rest = min(n, round(opts.get("rest", 0.0) / STEP_S))
    if n_rest:
        unit, extra = waveform(n - n_rest, rng, {**opts, "rest": 0.0})
        return np.concatenate([np.zeros(n_rest), unit]), extra
    dwell, distribution, mix = opts["dwell"], opts["dwell_dist"], np.asarray(opts["mix"], float)
    if mix[1] == 0 and mix[2] == 0:
        return aprbs(n, rng, dwell, distribution), {}
    per = max(2, round(opts["segment"] / STEP_S))
    out = np.empty(n)
    kinds = []
    level = rng.uniform()
    for start in range(0, n, per):
        m = min(per, n - start)
        kind = SEGMENT_KINDS[int(rng.choice(len(SEGMENT_KINDS), p=mix / mix.sum()))]
        if kind == "aprbs" or m < 2:
            piece = aprbs(m, rng, dwell, distribution)
        elif kind == "multisine":
            piece = _segment_multisine(m, rng)
        else:
            target = rng.uniform()
            piece = np.linspace(level, target, m)
        out[start : start + m] = piece
        level = float(piece[-1])
        kinds.append(kind)
    return out, {"segments": kinds}


def _input_spec(label: str, hold: Any, span: Any, default: float) -> float | tuple[float, float]:
    if hold is not None and span is not None:
        raise ProfileError(f"give either {label} or {label}_range, not both")
    if span is not None:
        try:
            lo, hi = (float(v) for v in span)
        except (TypeError, ValueError):
            raise ProfileError(f"{label}_range must be a (LO, HI) pair, got {span!r}") from None
        if not DUTY_MIN <= lo < hi <= DUTY_MAX:
            raise ProfileError(f"{label}_range {lo:g}:{hi:g}: need 0 <= LO < HI <= 100 %")
        return lo, hi
    try:
        value = float(default if hold is None else hold)
    except (TypeError, ValueError):
        raise ProfileError(f"{label} duty must be a number, got {hold!r}") from None
    if not (math.isfinite(value) and DUTY_MIN <= value <= DUTY_MAX):
        raise ProfileError(f"{label} duty {value:g} % is outside 0-100 %")
    return value


def aprbs_profile(
    duration: float = DURATION,
    seed: int | None = None,
    name: str = TYPE_NAME,
    pcsv: float | None = None,
    sol: float | None = None,
    pcsv_range: tuple[float, float] | None = None,
    sol_range: tuple[float, float] | None = None,
    **options: Any,
) -> Profile:
    """An APRBS profile on one or both duties, reproducible by ``seed``.

    As for every profile type: an input with a range varies over it, one without holds
    its constant (PCSV 10 %, SOL 100 % by default); with no range and no PCSV duty,
    PCSV varies over 10-30 %. ``options`` are those of :data:`OPTIONS`. Without a seed
    one is drawn and recorded in ``meta["seed"]``. Raises :class:`ProfileError` on bad
    input.
    """
    unknown = sorted(set(options) - set(OPTIONS))
    if unknown:
        raise ProfileError(
            f"profile {TYPE_NAME!r} takes no option {', '.join(unknown)} "
            f"(options: {', '.join(sorted(OPTIONS))})"
        )
    opts = {**OPTIONS, **options}
    check_options(opts)
    if pcsv_range is None and sol_range is None and pcsv is None:
        pcsv_range = PCSV_RANGE
    specs = {
        "pcsv": _input_spec("pcsv", pcsv, pcsv_range, PCSV_HOLD),
        "sol": _input_spec("sol", sol, sol_range, SOL_HOLD),
    }
    if seed is None:
        seed = int(np.random.SeedSequence().generate_state(1)[0])
    elif not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise ProfileError(f"seed must be a non-negative integer, got {seed!r}")
    rng = np.random.default_rng(seed)
    n = n_samples(duration)
    parameters: dict[str, Any] = {
        k: list(v) if isinstance(v, tuple) else v for k, v in opts.items()
    }
    meta: dict[str, Any] = {"type": TYPE_NAME, "seed": int(seed), "dt": STEP_S}
    duty: dict[str, np.ndarray] = {}
    for key, spec in specs.items():
        if isinstance(spec, tuple):
            unit, extra = waveform(n, rng, opts)
            duty[key] = spec[0] + (spec[1] - spec[0]) * unit
            parameters[f"{key}_range"] = list(spec)
            meta.update({f"{key}_{k}": v for k, v in extra.items()})
        else:
            duty[key] = np.full(n, spec)
            parameters[key] = spec
    meta["parameters"] = parameters
    meta["duration"] = round(n * STEP_S, 10)
    return Profile(
        t=time_grid(duration),
        pcsv_duty=quantise_duty(duty["pcsv"]),
        sol_duty=quantise_duty(duty["sol"]),
        name=name,
        meta=meta,
    )
