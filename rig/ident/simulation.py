"""The campaign offline: every preset through the plant model, no bus."""

from __future__ import annotations

from collections.abc import Sequence

from rig.ident.dataset import Record, record_from_arrays
from rig.vocab import CAMPAIGN_ORDER


def simulate_campaign(
    seed: int | None = 0,
    noise: bool = True,
    presets: Sequence[str] = CAMPAIGN_ORDER,
    cutoff_hz: float | None = 10.0,
) -> list[Record]:
    """The presets run offline through :func:`rig.plant.simulate` (experiment i: seed + i)."""
    from rig.plant import simulate
    from rig.profiles import PRESETS, build_profile

    records = []
    for i, name in enumerate(presets):
        profile = build_profile(name)
        sim = simulate(profile, seed=None if seed is None else seed + i, noise=noise)
        records.append(
            record_from_arrays(
                name,
                sim.pcsv_duty,
                sim.sol_duty,
                sim.p_eff,
                sim.p_line,
                kind=PRESETS[name].kind,
                cutoff_hz=cutoff_hz,
            )
        )
    return records
