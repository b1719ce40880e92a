"""The paper's seven data sets as named presets (two training sets, validations 1-5),
``combined-id``, a third training set beyond the paper for the coupled combined model, and
three APRBS training sets that cover the operating envelope (``aprbs-mpc-id``,
``aprbs-apc-id``, ``aprbs-id``: every duty level, dwells from 20 ms to 2 s, mixed with
multisine and ramp segments, each after a 2 s rest; docs/suite.md).

Defaults: PCSV works over 10-30 % (line pressure about 8 -> 5 bar). SOL works
over 20-100 %: from the negative-pressure region (clutch disengaged, about
-1.5 bar) through the kiss point near 50 % to saturation, where P_eff is
capped by the line pressure. MPC sets hold SOL at 100 %, APC sets hold PCSV
at 10 % (maximum supply). Random presets have fixed seeds so that every
campaign records the same excitation; validation seeds differ from the
training seeds.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from rig.vocab import PresetName, RecordKind

PCSV_RANGE = (10.0, 30.0)
SOL_RANGE = (20.0, 100.0)
PCSV_HOLD = 10.0
SOL_HOLD = 100.0
#: A duty within this of its hold value (%) counts as held (MPC: SOL, APC: PCSV).
HOLD_TOLERANCE = 0.5
#: APRBS training sets: shares of APRBS, multisine and ramp segments (rig.profiles.aprbs).
ENVELOPE_MIX = (0.6, 0.2, 0.2)
#: APRBS training sets start with this long at the ranges' low ends (s): every experiment starts
#: from rest, and at -20 C oil a filled clutch does not come back there within the record.
ENVELOPE_REST_S = 2.0


@dataclass(frozen=True)
class Preset:
    """A named profile: a type with fixed options, a duration and a seed.

    ``name`` is a :class:`rig.vocab.PresetName` value; ``kind`` says what it excites.
    """

    name: str
    kind: RecordKind
    description: str
    type: str
    options: MappingProxyType = field(default_factory=lambda: MappingProxyType({}))
    duration: float | None = None
    seed: int | None = None


def _preset(
    name: PresetName,
    kind: RecordKind,
    description: str,
    type_: str,
    duration: float | None,
    seed: int | None = None,
    **options: Any,
) -> Preset:
    return Preset(name.value, kind, description, type_, MappingProxyType(options), duration, seed)


#: The presets by name, in :data:`rig.vocab.CAMPAIGN_ORDER`.
PRESETS: dict[str, Preset] = {
    p.name: p
    for p in (
        _preset(
            PresetName.MPC_ID,
            RecordKind.MPC,
            "MPC training: 50-sine multisine (<= 10 Hz) on PCSV 10-30 %, SOL 100 %, 120 s",
            "multisine",
            120.0,
            seed=1,
            pcsv_range=PCSV_RANGE,
            sol=SOL_HOLD,
        ),
        _preset(
            PresetName.APC_ID,
            RecordKind.APC,
            "APC training: 50-sine multisine (<= 10 Hz) on SOL 20-100 %, PCSV 10 %, 120 s",
            "multisine",
            120.0,
            seed=2,
            sol_range=SOL_RANGE,
            pcsv=PCSV_HOLD,
        ),
        _preset(
            PresetName.COMBINED_ID,
            RecordKind.COMBINED,
            "coupled-model training (beyond the paper): independent 50-sine "
            "multisines (<= 10 Hz) on PCSV 10-30 % and SOL 20-100 %, 120 s",
            "multisine",
            120.0,
            seed=6,
            pcsv_range=PCSV_RANGE,
            sol_range=SOL_RANGE,
        ),
        _preset(
            PresetName.MPC_SLOW,
            RecordKind.MPC,
            "validation 1: slow PCSV ramp 10 -> 30 -> 10 %, SOL 100 %, 20 s",
            "ramp",
            20.0,
            pcsv_range=PCSV_RANGE,
            sol=SOL_HOLD,
        ),
        _preset(
            PresetName.MPC_STEP,
            RecordKind.MPC,
            "validation 2: PCSV steps 10/15/20/25/30 % up and down, 2.5 s each, SOL 100 %",
            "step",
            None,
            pcsv_range=PCSV_RANGE,
            sol=SOL_HOLD,
            levels=5,
            period=2.5,
        ),
        _preset(
            PresetName.APC_SLOW,
            RecordKind.APC,
            "validation 3: slow SOL ramp 20 -> 100 -> 20 %, PCSV 10 %, 20 s",
            "ramp",
            20.0,
            sol_range=SOL_RANGE,
            pcsv=PCSV_HOLD,
        ),
        _preset(
            PresetName.APC_STEP,
            RecordKind.APC,
            "validation 4: SOL steps 20/40/60/80/100 % up and down, 2.5 s each, PCSV 10 %",
            "step",
            None,
            sol_range=SOL_RANGE,
            pcsv=PCSV_HOLD,
            levels=5,
            period=2.5,
        ),
        _preset(
            PresetName.COMBINED,
            RecordKind.COMBINED,
            "validation 5: independent multisines on PCSV 10-30 % and SOL 20-100 %, 30 s",
            "multisine",
            30.0,
            seed=5,
            pcsv_range=PCSV_RANGE,
            sol_range=SOL_RANGE,
        ),
        _preset(
            PresetName.APRBS_MPC_ID,
            RecordKind.MPC,
            "envelope training (beyond the paper): APRBS/multisine/ramp on PCSV 10-30 %, "
            "SOL 100 %, 120 s",
            "aprbs",
            120.0,
            seed=8,
            pcsv_range=PCSV_RANGE,
            sol=SOL_HOLD,
            mix=ENVELOPE_MIX,
            rest=ENVELOPE_REST_S,
        ),
        _preset(
            PresetName.APRBS_APC_ID,
            RecordKind.APC,
            "envelope training (beyond the paper): APRBS/multisine/ramp on SOL 20-100 %, "
            "PCSV 10 %, 120 s",
            "aprbs",
            120.0,
            seed=9,
            sol_range=SOL_RANGE,
            pcsv=PCSV_HOLD,
            mix=ENVELOPE_MIX,
            rest=ENVELOPE_REST_S,
        ),
        _preset(
            PresetName.APRBS_ID,
            RecordKind.COMBINED,
            "envelope training (beyond the paper): APRBS/multisine/ramp on PCSV 10-30 % and "
            "SOL 20-100 %, 120 s",
            "aprbs",
            120.0,
            seed=7,
            pcsv_range=PCSV_RANGE,
            sol_range=SOL_RANGE,
            mix=ENVELOPE_MIX,
            rest=ENVELOPE_REST_S,
        ),
    )
}
#: The training sets of each model kind: the paper's (and combined-id), then the APRBS ones.
PAPER_TRAINING: dict[str, str] = {
    RecordKind.MPC: PresetName.MPC_ID.value,
    RecordKind.APC: PresetName.APC_ID.value,
    RecordKind.COMBINED: PresetName.COMBINED_ID.value,
}
ENVELOPE_TRAINING: dict[str, str] = {
    RecordKind.MPC: PresetName.APRBS_MPC_ID.value,
    RecordKind.APC: PresetName.APRBS_APC_ID.value,
    RecordKind.COMBINED: PresetName.APRBS_ID.value,
}
#: Every training set, and the validations (the paper's 1-5) in campaign order.
TRAINING_PRESETS = tuple(name for name in PRESETS if name.endswith("-id"))
VALIDATION_PRESETS = tuple(name for name in PRESETS if not name.endswith("-id"))
