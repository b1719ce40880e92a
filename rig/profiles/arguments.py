"""Command-line options for profiles, shared by ``rig simulate`` and ``rig excite``."""

from __future__ import annotations

import argparse

from rig.profiles.builder import TYPES, build_profile
from rig.profiles.presets import PRESETS
from rig.profiles.profile import Profile

#: (option dest, build_profile keyword) for every per-type option.
_OPTIONS = (
    ("freq", "freq"),
    ("band", "band"),
    ("n_sines", "n_sines"),
    ("crest", "crest"),
    ("spacing", "spacing"),
    ("levels", "levels"),
    ("period", "period"),
    ("order", "order"),
    ("cycles", "cycles"),
    ("file", "file"),
    ("interp", "interp"),
    ("dwell", "dwell"),
    ("dwell_dist", "dwell_dist"),
    ("mix", "mix"),
    ("segment", "segment"),
    ("rest", "rest"),
)


def _value_or_range(text: str, expected: str) -> float | tuple[float, float]:
    """``V`` or ``LO:HI``."""
    try:
        if ":" in text:
            lo, hi = text.split(":")
            return float(lo), float(hi)
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None


def _duty_spec(text: str) -> float | tuple[float, float]:
    """``D`` (constant duty, %) or ``LO:HI`` (range)."""
    return _value_or_range(text, "a duty D or a range LO:HI in %")


def _band_spec(text: str) -> float | tuple[float, float]:
    """``HI`` or ``LO:HI`` in Hz."""
    return _value_or_range(text, "HI or LO:HI in Hz")


def _dwell_spec(text: str) -> tuple[float, float]:
    """``LO:HI`` in seconds."""
    value = _value_or_range(text, "a dwell range LO:HI in s")
    if not isinstance(value, tuple):
        raise argparse.ArgumentTypeError(f"expected a dwell range LO:HI in s, got {text!r}")
    return value


def _mix_spec(text: str) -> tuple[float, float, float]:
    """``A:M:R``: shares of APRBS, multisine and ramp segments."""
    try:
        a, m, r = (float(part) for part in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected shares A:M:R, got {text!r}") from None
    return a, m, r


def add_profile_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the positional PROFILE and the profile options to ``parser``."""
    parser.add_argument(
        "profile",
        metavar="PROFILE",
        help=f"profile type ({', '.join(TYPES)}) or preset ({', '.join(PRESETS)})",
    )
    group = parser.add_argument_group(
        "profile options",
        "Duties in %. Without any range PCSV varies over 10-30 % and SOL holds 100 %; "
        "an input without a range holds its constant (default PCSV 10 %, SOL 100 %). "
        "Options given with a preset override the preset's.",
    )
    group.add_argument("--duration", type=float, metavar="S", help="length in seconds")
    group.add_argument(
        "--seed", type=int, metavar="N", help="seed of the random draws (multisine, random steps)"
    )
    group.add_argument(
        "--pcsv", type=_duty_spec, metavar="D|LO:HI", help="PCSV duty: constant D or range LO:HI"
    )
    group.add_argument(
        "--sol", type=_duty_spec, metavar="D|LO:HI", help="SOL duty: constant D or range LO:HI"
    )
    group.add_argument("--freq", type=float, metavar="HZ", help="sine: frequency (default 0.5)")
    group.add_argument(
        "--band",
        type=_band_spec,
        metavar="HI|LO:HI",
        help="multisine: band in Hz (default 0.05:10)",
    )
    group.add_argument(
        "--n-sines", type=int, metavar="N", help="multisine: number of sines (default 50)"
    )
    group.add_argument(
        "--crest",
        choices=("random", "low"),
        help="multisine: random phases (default) or low crest factor",
    )
    group.add_argument(
        "--spacing",
        choices=("log", "linear"),
        help="multisine: log-spaced frequencies (default) or harmonics of one base",
    )
    group.add_argument("--levels", type=int, metavar="N", help="step: number of levels (default 5)")
    group.add_argument(
        "--period", type=float, metavar="S", help="step: hold time per level (default 2)"
    )
    group.add_argument(
        "--order", choices=("updown", "random"), help="step: level order (default updown)"
    )
    group.add_argument(
        "--cycles", type=float, metavar="N", help="ramp: up-down cycles (default 1; 0.5 = up only)"
    )
    group.add_argument(
        "--file", metavar="CSV", help="csv: trajectory file with columns t,pcsv_duty,sol_duty"
    )
    group.add_argument(
        "--interp", choices=("linear", "hold"), help="csv: resampling to 10 ms (default linear)"
    )
    group.add_argument(
        "--dwell", type=_dwell_spec, metavar="LO:HI", help="aprbs: dwell range in s (0.02:2)"
    )
    group.add_argument(
        "--dwell-dist", choices=("log", "uniform"), help="aprbs: dwell distribution (default log)"
    )
    group.add_argument(
        "--mix",
        type=_mix_spec,
        metavar="A:M:R",
        help="aprbs: shares of APRBS, multisine and ramp segments (default 1:0:0)",
    )
    group.add_argument(
        "--segment", type=float, metavar="S", help="aprbs: length of mixed segments (default 10)"
    )
    group.add_argument(
        "--rest",
        type=float,
        metavar="S",
        help="aprbs: seconds at the ranges' low ends before the sequence (default 0)",
    )


def profile_from_args(args: argparse.Namespace) -> Profile:
    """Build the profile named by ``args.profile`` with the options given on the command line."""
    options = {
        key: getattr(args, dest) for dest, key in _OPTIONS if getattr(args, dest, None) is not None
    }
    for key in ("pcsv", "sol"):
        value = getattr(args, key, None)
        if isinstance(value, tuple):
            options[f"{key}_range"] = value
        elif value is not None:
            options[key] = value
    return build_profile(args.profile, duration=args.duration, seed=args.seed, **options)
