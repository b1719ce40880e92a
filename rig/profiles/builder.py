"""``build_profile``: every profile type and preset, with validated options."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rig.errors import ProfileError
from rig.profiles import aprbs, csvfile, multisine, shapes
from rig.profiles.presets import PCSV_HOLD, PCSV_RANGE, PRESETS, SOL_HOLD
from rig.profiles.profile import NYQUIST, Profile, n_samples, quantise_duty, time_grid
from rig.vocab import STEP_S

INPUTS = ("pcsv", "sol")
INPUT_OPTIONS = ("pcsv", "sol", "pcsv_range", "sol_range")
DEFAULT_HOLD = {"pcsv": PCSV_HOLD, "sol": SOL_HOLD}


@dataclass(frozen=True)
class ProfileType:
    """A profile type: its description, its own options with defaults, its default duration."""

    name: str
    description: str
    options: dict[str, Any]
    duration: float | None


TYPES: dict[str, ProfileType] = {
    t.name: t
    for t in (
        ProfileType("const", "constant duties (--pcsv D --sol D)", {}, 10.0),
        ProfileType(
            "ramp",
            "slow triangle LO -> HI -> LO per varying input, for steady-state maps",
            {"cycles": 1.0},
            20.0,
        ),
        ProfileType(
            "step",
            "staircase over LEVELS levels of the range, each held PERIOD s",
            {"levels": 5, "period": 2.0, "order": "updown"},
            None,
        ),
        ProfileType("sine", "one sine at FREQ Hz spanning the range", {"freq": 0.5}, 10.0),
        ProfileType(
            "multisine",
            "N_SINES sines with random magnitudes and phases in BAND (the paper's)",
            {"n_sines": 50, "band": (0.05, 10.0), "crest": "random", "spacing": "log"},
            120.0,
        ),
        ProfileType(aprbs.TYPE_NAME, aprbs.DESCRIPTION, dict(aprbs.OPTIONS), aprbs.DURATION),
        ProfileType(
            "csv",
            "a duty trajectory from FILE (columns t,pcsv_duty,sol_duty)",
            {"file": None, "interp": "linear"},
            None,
        ),
    )
}


def build_profile(
    name: str, duration: float | None = None, seed: int | None = None, **options: Any
) -> Profile:
    """Build the profile type or preset ``name``.

    Inputs: ``pcsv=D`` / ``sol=D`` hold a constant duty (%), ``pcsv_range=(LO, HI)``
    / ``sol_range=(LO, HI)`` make an input vary over the range. With no range
    given, PCSV varies over 10-30 % and SOL holds 100 %; an input without a
    range holds its constant (default PCSV 10 %, SOL 100 %). Preset options are
    overridden by any given here. Raises :class:`ProfileError` on bad input.
    """
    preset = PRESETS.get(name)
    if preset is not None:
        merged = dict(preset.options)
        for key in INPUTS:  # a user's pcsv/sol (or range) replaces the preset's
            if key in options or f"{key}_range" in options:
                merged.pop(key, None)
                merged.pop(f"{key}_range", None)
        merged.update(options)
        profile = _build_type(
            preset.type,
            name,
            duration or preset.duration,
            preset.seed if seed is None else seed,
            merged,
        )
        profile.meta.update(preset=name, kind=str(preset.kind))
        return profile
    if name not in TYPES:
        raise ProfileError(
            f"unknown profile {name!r}; types: {', '.join(TYPES)}; presets: {', '.join(PRESETS)}"
        )
    return _build_type(name, name, duration, seed, options)


def _build_type(
    type_name: str, name: str, duration: float | None, seed: int | None, options: dict[str, Any]
) -> Profile:
    kind = TYPES[type_name]
    allowed = set(kind.options) | set(INPUT_OPTIONS)
    unknown = sorted(set(options) - allowed)
    if unknown:
        raise ProfileError(
            f"profile {type_name!r} takes no option {', '.join(unknown)} "
            f"(options: {', '.join(sorted(allowed))})"
        )
    opts = {**kind.options, **options}
    _check_type_options(type_name, opts)
    if duration is not None:
        duration = _positive("duration", duration)
    random = type_name in ("multisine", aprbs.TYPE_NAME) or (
        type_name == "step" and opts["order"] == "random"
    )
    if random and seed is None:
        seed = int(np.random.SeedSequence().generate_state(1)[0])  # 32 bits of OS entropy
    elif seed is not None and (not isinstance(seed, (int, np.integer)) or seed < 0):
        raise ProfileError(f"seed must be a non-negative integer, got {seed!r}")
    rng = np.random.default_rng(seed)
    meta: dict[str, Any] = {"type": type_name, "seed": seed if random else None, "dt": STEP_S}

    if type_name == "csv":
        t, pcsv, sol, parameters = _from_csv(opts, duration)
    else:
        inputs = _resolve_inputs(type_name, opts)
        if duration is None:
            duration = kind.duration if kind.duration is not None else _step_duration(opts)
        n = n_samples(duration)
        t = time_grid(duration)
        duty: dict[str, np.ndarray] = {}
        parameters = {k: _jsonable(v) for k, v in opts.items() if k in kind.options}
        for key in INPUTS:
            spec = inputs[key]
            if isinstance(spec, tuple):
                unit, extra = WAVEFORMS[type_name](n, rng, opts)
                duty[key] = spec[0] + (spec[1] - spec[0]) * unit
                parameters[f"{key}_range"] = list(spec)
                meta.update({f"{key}_{k}": v for k, v in extra.items()})
            else:
                duty[key] = np.full(n, float(spec))
                parameters[key] = float(spec)
        pcsv, sol = duty["pcsv"], duty["sol"]
    meta["parameters"] = parameters
    meta["duration"] = round(len(t) * STEP_S, 10)
    return Profile(
        t=t, pcsv_duty=quantise_duty(pcsv), sol_duty=quantise_duty(sol), name=name, meta=meta
    )


def _multisine(n: int, rng: np.random.Generator, opts: dict[str, Any]) -> tuple[np.ndarray, dict]:
    x, crest = multisine.multisine(
        n, rng, int(opts["n_sines"]), opts["band"], opts["spacing"], opts["crest"]
    )
    return 0.5 * (x + 1.0), {"crest_factor": round(crest, 4)}


WAVEFORMS: dict[str, Callable[[int, np.random.Generator, dict], tuple[np.ndarray, dict]]] = {
    "ramp": lambda n, rng, o: (shapes.ramp(n, o["cycles"]), {}),
    "step": lambda n, rng, o: (shapes.step(n, o["levels"], o["period"], o["order"], rng), {}),
    "sine": lambda n, rng, o: (shapes.sine(n, o["freq"]), {}),
    "multisine": _multisine,
    aprbs.TYPE_NAME: aprbs.waveform,
}


def _resolve_inputs(type_name: str, opts: dict[str, Any]) -> dict[str, float | tuple[float, float]]:
    """Per input either a constant duty or a ``(lo, hi)`` range, defaults applied."""
    for key in INPUTS:
        if opts.get(key) is not None and opts.get(f"{key}_range") is not None:
            raise ProfileError(f"give either {key} or {key}_range, not both")
    ranges = {
        key: _range(f"{key}_range", opts[f"{key}_range"])
        for key in INPUTS
        if opts.get(f"{key}_range") is not None
    }
    if type_name == "const":
        if ranges:
            raise ProfileError("profile 'const' takes constant duties only (--pcsv D --sol D)")
    elif not ranges and opts.get("pcsv") is None:
        ranges["pcsv"] = PCSV_RANGE
    return {
        key: ranges[key]
        if key in ranges
        else _duty(key, DEFAULT_HOLD[key] if opts.get(key) is None else opts[key])
        for key in INPUTS
    }


def _step_duration(opts: dict[str, Any]) -> float:
    """Default step duration: up through every level and back down (2 LEVELS - 1 holds)."""
    return (2 * opts["levels"] - 1) * opts["period"]


def _check_type_options(type_name: str, opts: dict[str, Any]) -> None:
    if type_name == "ramp":
        cycles = _positive("cycles", opts["cycles"])
        if abs(2 * cycles - round(2 * cycles)) > 1e-9:
            raise ProfileError(f"cycles must be a multiple of 0.5, got {cycles:g}")
    elif type_name == "step":
        levels = opts["levels"]
        if not isinstance(levels, (int, np.integer)) or levels < 2:
            raise ProfileError(f"levels must be an integer of at least 2, got {levels!r}")
        if _positive("period", opts["period"]) < STEP_S:
            raise ProfileError(f"period must be at least {STEP_S:g} s, got {opts['period']:g}")
        _choice("order", opts["order"], ("updown", "random"))
    elif type_name == "sine":
        if _positive("freq", opts["freq"]) >= NYQUIST:
            raise ProfileError(
                f"freq {opts['freq']:g} Hz is not below the {NYQUIST:g} Hz Nyquist frequency "
                "of the 10 ms grid"
            )
    elif type_name == "multisine":
        n_sines = opts["n_sines"]
        if not isinstance(n_sines, (int, np.integer)) or n_sines < 1:
            raise ProfileError(f"n_sines must be a positive integer, got {n_sines!r}")
        opts["band"] = _band(opts["band"])
        _choice("crest", opts["crest"], ("random", "low"))
        _choice("spacing", opts["spacing"], ("log", "linear"))
    elif type_name == aprbs.TYPE_NAME:
        aprbs.check_options(opts)
    elif type_name == "csv":
        if opts["file"] is None:
            raise ProfileError("profile 'csv' needs a file (--file CSV)")
        _choice("interp", opts["interp"], ("linear", "hold"))


def _from_csv(opts: dict[str, Any], duration: float | None):
    for key in INPUT_OPTIONS:
        if opts.get(key) is not None:
            raise ProfileError(f"profile 'csv' takes its duties from the file, not from {key}")
    path = Path(opts["file"])
    t_file, pcsv_file, sol_file = csvfile.read_trajectory(path)
    available = csvfile.span_samples(t_file)
    n = available if duration is None else n_samples(duration)
    if n > available:
        raise ProfileError(
            f"{path}: duration {duration:g} s exceeds the {available * STEP_S:g} s in the file"
        )
    if n < 2:
        raise ProfileError(f"{path}: spans less than two 10 ms steps")
    pcsv = csvfile.resample(t_file, pcsv_file, n, opts["interp"])
    sol = csvfile.resample(t_file, sol_file, n, opts["interp"])
    parameters = {"file": str(path), "interp": opts["interp"], "t0": float(t_file[0])}
    return STEP_S * np.arange(n), pcsv, sol, parameters


def _duty(label: str, value: Any) -> float:
    number = _finite(label, value)
    if not 0.0 <= number <= 100.0:
        raise ProfileError(f"{label} duty {number:g} % is outside 0-100 %")
    return number


def _range(label: str, value: Any) -> tuple[float, float]:
    try:
        lo, hi = value
    except (TypeError, ValueError):
        raise ProfileError(f"{label} must be a (LO, HI) pair, got {value!r}") from None
    lo, hi = _duty(label, lo), _duty(label, hi)
    if lo >= hi:
        raise ProfileError(f"{label} {lo:g}:{hi:g}: LO must be below HI")
    return lo, hi


def _band(value: Any) -> tuple[float, float]:
    if isinstance(value, (int, float, np.number)):
        value = (TYPES["multisine"].options["band"][0], value)
    try:
        lo, hi = (_finite("band", v) for v in value)
    except (TypeError, ValueError):
        raise ProfileError(f"band must be HI or (LO, HI) in Hz, got {value!r}") from None
    if hi > NYQUIST:
        raise ProfileError(
            f"band {lo:g}-{hi:g} Hz reaches above the {NYQUIST:g} Hz Nyquist frequency "
            "of the 10 ms grid"
        )
    if not 0.0 <= lo < hi:
        raise ProfileError(f"band {lo:g}-{hi:g} Hz: need 0 <= LO < HI")
    return lo, hi


def _positive(label: str, value: Any) -> float:
    number = _finite(label, value)
    if number <= 0:
        raise ProfileError(f"{label} must be positive, got {number:g}")
    return number


def _finite(label: str, value: Any) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ProfileError(f"{label} must be a number, got {value!r}") from None
    if not math.isfinite(number):
        raise ProfileError(f"{label} must be finite, got {value!r}")
    return number


def _choice(label: str, value: Any, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ProfileError(f"{label} must be one of {', '.join(choices)}, got {value!r}")


def _jsonable(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value
