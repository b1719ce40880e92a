"""First-principles plant of the cascade hydraulic actuator (You & Hahn 2012).

MPC (10 states): PCSV coil, bleed poppet, pilot pressure, main regulator, line pressure,
solenoid-feed reducing valve and feed pressure. APC (9 states): SOL coil, 3-way ball,
signal pressure, pressure-feedback valve, engaging and disengaging pressures, clutch
piston. Inputs: PCSV and SOL duty (%); outputs: line pressure and effective clutch
pressure (engaging - disengaging), bar, as the TCU's transducers see them.
Equations, parameters and calibration: docs/plant.md.
"""

from rig.plant.model import (
    OIL_TEMP_RANGE_C,
    STATE_NAMES,
    STEP_S,
    Plant,
    SimResult,
    simulate,
    viscosity_cst,
)
from rig.plant.params import DEFAULT_PARAMS_PATH, PlantParams, load_params

__all__ = [
    "DEFAULT_PARAMS_PATH",
    "OIL_TEMP_RANGE_C",
    "STATE_NAMES",
    "STEP_S",
    "Plant",
    "PlantParams",
    "SimResult",
    "load_params",
    "simulate",
    "viscosity_cst",
]
