"""The campaign offline: every preset through the plant model, no bus."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

from rig.ident.dataset import Record, record_from_arrays
from rig.ident.recipe import DEFAULT_OIL_TEMP_C
from rig.vocab import CAMPAIGN_ORDER

if TYPE_CHECKING:
    from rig.plant import PlantParams


def simulate_campaign(
    seed: int | None = 0,
    noise: bool = True,
    presets: Sequence[str] = CAMPAIGN_ORDER,
    cutoff_hz: float | None = 10.0,
    params: PlantParams | None = None,
    oil_temp_c: float = DEFAULT_OIL_TEMP_C,
) -> list[Record]:
    """The presets run offline through :func:`rig.plant.simulate` (experiment i: seed + i).

    ``params`` is the unit (default: the shipped parameters), ``oil_temp_c`` its oil
    temperature; each record's ``meta["oil_temp_c"]`` says which it was.
    """
    from rig.plant import simulate
    from rig.profiles import PRESETS, build_profile

    records = []
    for i, name in enumerate(presets):
        profile = build_profile(name)
        sim = simulate(
            profile,
            params=params,
            oil_temp_c=oil_temp_c,
            seed=None if seed is None else seed + i,
            noise=noise,
        )
        rec = record_from_arrays(
            name,
            sim.pcsv_duty,
            sim.sol_duty,
            sim.p_eff,
            sim.p_line,
            kind=PRESETS[name].kind,
            cutoff_hz=cutoff_hz,
        )
        rec.meta["oil_temp_c"] = float(oil_temp_c)
        records.append(rec)
    return records
