"""``Plant.set_params``: new physical parameters from the next step on, nothing else touched."""

from __future__ import annotations

import numpy as np
import pytest

from rig.errors import ConfigError
from rig.plant import Plant, load_params


def run(plant: Plant, steps: int, pcsv: float = 30.0, sol: float = 60.0) -> np.ndarray:
    return np.array([plant.step(pcsv, sol) for _ in range(steps)])


def test_set_params_changes_the_plant_from_the_next_step_and_back_continues_bit_identically():
    params = load_params()
    leaky = params.replace(
        {"apc.engaging_leakage_cm3_s_per_bar": params["apc.engaging_leakage_cm3_s_per_bar"] * 4}
    )
    reference, changed = Plant(params, seed=3), Plant(params, seed=3)
    assert np.array_equal(run(reference, 50), run(changed, 50))
    changed.set_params(leaky)
    assert changed.params is leaky
    faulty, healthy = run(changed, 100), run(reference, 100)
    assert not np.array_equal(faulty[:, 1], healthy[:, 1])
    changed.set_params(params)
    assert changed.time == reference.time  # no restart
    fresh, again = Plant(params, seed=3), Plant(params, seed=3)
    run(fresh, 30)
    run(again, 30)
    again.set_params(leaky)
    again.set_params(params)  # before any step: nothing changed at all
    assert np.array_equal(run(fresh, 200), run(again, 200))


def test_set_params_refuses_a_change_of_the_fields_fixed_at_construction():
    params = load_params()
    plant = Plant(params)
    for fixed in ("numerics.substep_ms", "sensor.noise_rms_bar", "apc.sol_pwm_frequency_hz"):
        with pytest.raises(ConfigError, match=f"{fixed} is fixed when the plant is made"):
            plant.set_params(params.replace({fixed: params[fixed] * 1.5}))
    assert plant.params is params
