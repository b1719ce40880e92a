"""Excitation profiles on the 10 ms grid: types, the paper's presets and their CLI options.

>>> from rig.profiles import build_profile
>>> profile = build_profile("multisine", duration=30, seed=3, sol_range=(20, 100), pcsv=10)
>>> float(profile.t[1]), len(profile)
(0.01, 3000)
"""

from rig.profiles.arguments import add_profile_arguments, profile_from_args
from rig.profiles.builder import TYPES, ProfileType, build_profile
from rig.profiles.presets import PCSV_HOLD, PCSV_RANGE, PRESETS, SOL_HOLD, SOL_RANGE, Preset
from rig.profiles.profile import NYQUIST, Profile

__all__ = [
    "NYQUIST",
    "PCSV_HOLD",
    "PCSV_RANGE",
    "PRESETS",
    "SOL_HOLD",
    "SOL_RANGE",
    "TYPES",
    "Preset",
    "Profile",
    "ProfileType",
    "add_profile_arguments",
    "build_profile",
    "profile_from_args",
]
