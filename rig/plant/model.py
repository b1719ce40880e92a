"""The plant as the emulated TCU drives it: :class:`Plant` (one 10 ms step at a time) and
:func:`simulate` (a whole duty trajectory).

>>> from rig.plant import Plant
>>> plant = Plant(seed=1)
>>> p_line, p_eff = plant.step(10.0, 100.0)
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rig.errors import ConfigError
from rig.plant import kernel
from rig.plant.kernel import APC_STATE_NAMES, MPC_STATE_NAMES
from rig.plant.params import PlantParams, load_params
from rig.vocab import STEP_S

OIL_TEMP_RANGE_C = (-20.0, 90.0)
STATE_NAMES = MPC_STATE_NAMES + APC_STATE_NAMES
SETTLE_S = 3.0
BAR = 1e5

# Settled states by (parameter vector, substep, PWM period, duties): settling costs 300 steps.
_SETTLED: dict[tuple, np.ndarray] = {}
_SETTLED_MAX = 64


def viscosity_cst(params: PlantParams, oil_temp_c: float) -> float:
    """Kinematic viscosity (cSt) from the Walther fit through the 40 C and 100 C points."""
    t1, t2 = math.log10(313.15), math.log10(373.15)
    w1 = math.log10(math.log10(params["oil.viscosity_40c_cst"] + 0.7))
    w2 = math.log10(math.log10(params["oil.viscosity_100c_cst"] + 0.7))
    slope = (w2 - w1) / (t2 - t1)
    w = w1 + slope * (math.log10(oil_temp_c + 273.15) - t1)
    return 10.0 ** (10.0**w) - 0.7


def coil_resistance(params: PlantParams, key: str, oil_temp_c: float) -> float:
    """Copper coil resistance at the oil temperature."""
    tempco = params["electrical.copper_tempco_per_k"]
    return params[key] * (1.0 + tempco * (oil_temp_c - params["electrical.coil_reference_temp_c"]))


def check_oil_temp(oil_temp_c: float) -> float:
    lo, hi = OIL_TEMP_RANGE_C
    if not (isinstance(oil_temp_c, (int, float)) and lo <= oil_temp_c <= hi):
        raise ConfigError(f"oil temperature {oil_temp_c} C: must be within {lo:g}..{hi:g} C")
    return float(oil_temp_c)


def derive(params: PlantParams, oil_temp_c: float) -> np.ndarray:
    """The kernel's SI parameter vector for one oil temperature."""
    p = params
    nu_ratio = viscosity_cst(p, oil_temp_c) / viscosity_cst(p, 40.0)
    share = p["oil.viscous_damping_fraction"]
    rate_max = p["numerics.max_damping_rate_per_s"]
    mm, cm2, cm3, g = 1e-3, 1e-4, 1e-6, 1e-3
    compliance = cm3 / BAR  # cm3/bar -> m3/Pa
    leak = cm3 / BAR / nu_ratio  # cm3/s/bar at 40 C -> m3/s/Pa at oil temperature

    def area(d_mm: float) -> float:
        return math.pi / 4.0 * (d_mm * mm) ** 2

    def damping(key: str) -> float:
        return p[key] * (1.0 - share + share * nu_ratio)

    def mass(key_mass: str, b: float) -> float:
        return max(p[key_mass] * g, b / rate_max)

    prm = np.zeros(kernel.N_PARAMS)

    def put(name: str, value: float) -> None:
        prm[kernel.PARAM_NAMES.index(name)] = value

    put("k_orifice", p["oil.discharge_coefficient"] * math.sqrt(2.0 / p["oil.density_kg_m3"]))
    put(
        "pcr",
        BAR * max(p["oil.critical_pressure_min_bar"], p["oil.critical_pressure_bar"] * nu_ratio),
    )
    put("bulk_liquid", p["oil.liquid_bulk_modulus_mpa"] * 1e6)
    put("air_fraction", p["oil.entrained_air_percent"] / 100.0)
    put("flow_force", p["oil.flow_force_coefficient"])
    put("v_battery", p["electrical.battery_voltage_v"])
    put("v_diode", p["electrical.diode_drop_v"])
    put("p_min", p["oil.cavitation_pressure_bar"] * BAR)

    put("pcsv_r", coil_resistance(p, "mpc.pcsv_coil_resistance_ohm", oil_temp_c))
    put("pcsv_l", p["mpc.pcsv_coil_inductance_mh"] * 1e-3)
    put("pcsv_kf", p["mpc.pcsv_force_constant_n_per_a"])
    put("pcsv_isat", p["mpc.pcsv_saturation_current_a"])
    b = damping("mpc.poppet_damping_n_s_per_m")
    put("poppet_b", b)
    put("poppet_m", mass("mpc.poppet_mass_g", b))
    put("poppet_k", p["mpc.poppet_spring_rate_n_per_mm"] / mm)
    put("poppet_f0", p["mpc.poppet_spring_preload_n"])
    put("poppet_seat_perimeter", math.pi * p["mpc.poppet_seat_diameter_mm"] * mm)
    put("poppet_seat_area", area(p["mpc.poppet_seat_diameter_mm"]))
    put("poppet_stroke", p["mpc.poppet_stroke_mm"] * mm)
    put("pilot_feed_area", area(p["mpc.pilot_feed_orifice_mm"]))
    put("pilot_volume", p["mpc.pilot_volume_cm3"] * cm3)
    put("pilot_compliance", p["mpc.pilot_damper_cm3_per_bar"] * compliance)
    put("pilot_leak", p["mpc.pilot_leakage_cm3_s_per_bar"] * leak)

    b = damping("mpc.regulator_damping_n_s_per_m")
    put("reg_b", b)
    put("reg_m", mass("mpc.regulator_mass_g", b))
    put("reg_k", p["mpc.regulator_spring_rate_n_per_mm"] / mm)
    put("reg_f0", p["mpc.regulator_spring_preload_n"])
    put("reg_fc", p["mpc.regulator_friction_n"])
    put("reg_feedback_area", p["mpc.regulator_feedback_area_cm2"] * cm2)
    put("reg_pilot_area", p["mpc.regulator_pilot_area_cm2"] * cm2)
    put("reg_width", p["mpc.regulator_metering_width_mm"] * mm)
    put("reg_overlap", p["mpc.regulator_overlap_mm"] * mm)
    put("reg_stroke", p["mpc.regulator_stroke_mm"] * mm)
    put("line_volume", p["mpc.line_volume_cm3"] * cm3)
    put("line_compliance", p["mpc.line_extra_compliance_cm3_per_bar"] * compliance)
    put("line_leak", p["mpc.line_leakage_cm3_s_per_bar"] * leak)
    put("pump_flow", p["pump.displacement_cm3"] * cm3 * p["pump.speed_rpm"] / 60.0)
    put("pump_leak", p["pump.leakage_cm3_s_per_bar"] * leak)

    b = damping("mpc.feed_valve_damping_n_s_per_m")
    put("feed_b", b)
    put("feed_m", mass("mpc.feed_valve_mass_g", b))
    put("feed_k", p["mpc.feed_valve_spring_rate_n_per_mm"] / mm)
    put("feed_f0", p["mpc.feed_valve_spring_preload_n"])
    put("feed_area", p["mpc.feed_valve_area_cm2"] * cm2)
    put("feed_width", p["mpc.feed_valve_metering_width_mm"] * mm)
    put("feed_cut", p["mpc.feed_valve_cut_mm"] * mm)
    put("feed_overlap", p["mpc.feed_valve_overlap_mm"] * mm)
    put("feed_stroke", p["mpc.feed_valve_stroke_mm"] * mm)
    put("feed_volume", p["mpc.feed_volume_cm3"] * cm3)
    put("feed_compliance", p["mpc.feed_extra_compliance_cm3_per_bar"] * compliance)
    put("feed_leak", p["mpc.feed_leakage_cm3_s_per_bar"] * leak)

    put("sol_r", coil_resistance(p, "apc.sol_coil_resistance_ohm", oil_temp_c))
    put("sol_l", p["apc.sol_coil_inductance_mh"] * 1e-3)
    put("sol_km", p["apc.sol_force_constant_n_mm2_per_a2"] * mm * mm)
    put("sol_gap0", p["apc.sol_residual_gap_mm"] * mm)
    b = damping("apc.ball_damping_n_s_per_m")
    put("ball_b", b)
    put("ball_m", mass("apc.ball_mass_g", b))
    put("ball_f0", p["apc.ball_spring_preload_n"])
    put("ball_stroke", p["apc.ball_stroke_mm"] * mm)
    put("ball_seat_area", area(p["apc.ball_seat_diameter_mm"]))
    put("ball_supply_perimeter", math.pi * p["apc.ball_seat_diameter_mm"] * mm)
    put("ball_exhaust_perimeter", math.pi * p["apc.ball_seat_diameter_mm"] * mm)
    put("signal_in_area", area(p["apc.signal_supply_orifice_mm"]))
    put("signal_out_area", area(p["apc.signal_exhaust_orifice_mm"]))
    put("signal_volume", p["apc.signal_volume_cm3"] * cm3)
    put("signal_compliance", p["apc.signal_damper_cm3_per_bar"] * compliance)

    b = damping("apc.feedback_valve_damping_n_s_per_m")
    put("fbv_b", b)
    put("fbv_m", mass("apc.feedback_valve_mass_g", b))
    put("fbv_k", p["apc.feedback_valve_spring_rate_n_per_mm"] / mm)
    put("fbv_f0", p["apc.feedback_valve_spring_preload_n"])
    put("fbv_fc", p["apc.feedback_valve_friction_n"])
    a_fb = p["apc.feedback_valve_feedback_area_cm2"] * cm2
    put("fbv_feedback_area", a_fb)
    put("fbv_signal_area", a_fb * p["apc.feedback_valve_area_ratio"])
    put("fbv_width", p["apc.feedback_valve_metering_width_mm"] * mm)
    put("fbv_underlap", p["apc.feedback_valve_underlap_mm"] * mm)
    put("fbv_port", p["apc.feedback_valve_port_opening_mm"] * mm)
    put("fbv_stroke", p["apc.feedback_valve_stroke_mm"] * mm)

    put("eng_volume", p["apc.engaging_volume_cm3"] * cm3)
    put("eng_compliance", p["apc.engaging_damper_cm3_per_bar"] * compliance)
    put("eng_leak", p["apc.engaging_leakage_cm3_s_per_bar"] * leak)
    put("piston_area", p["apc.piston_area_cm2"] * cm2)
    put("piston_fill_stroke", p["apc.piston_fill_stroke_mm"] * mm)
    put("piston_max_stroke", p["apc.piston_max_stroke_mm"] * mm)
    put("return_f0", p["apc.return_spring_preload_n"])
    put("return_k", p["apc.return_spring_rate_n_per_mm"] / mm)
    put("pack_k", p["apc.pack_stiffness_n_per_mm"] / mm)
    put("piston_fc", p["apc.seal_friction_n"])
    put("piston_b", damping("apc.piston_damping_n_s_per_m"))
    put("dis_supply", p["apc.disengaging_supply_bar"] * BAR)
    put("dis_feed_area", area(p["apc.disengaging_feed_orifice_mm"]))
    put("dis_volume", p["apc.disengaging_volume_cm3"] * cm3)
    put("dis_compliance", p["apc.disengaging_damper_cm3_per_bar"] * compliance)
    put("vent_area", area(p["apc.vent_orifice_mm"]))
    put("vent_start", p["apc.vent_start_mm"] * mm)
    put("vent_travel", p["apc.vent_travel_mm"] * mm)

    put("sensor_tau", p["sensor.lag_ms"] * 1e-3)
    return prm


@dataclass
class SimResult:
    """A simulated run on the 10 ms grid: row k holds the duties applied during step k
    (from ``t[k]``) and the sensed pressures sampled at the end of that step."""

    t: np.ndarray
    pcsv_duty: np.ndarray
    sol_duty: np.ndarray
    p_line: np.ndarray
    p_eff: np.ndarray

    COLUMNS = ("t", "pcsv_duty", "sol_duty", "p_line", "p_eff")

    def write_csv(self, path: str | Path) -> None:
        """CSV with header ``t,pcsv_duty,sol_duty,p_line,p_eff`` (s, %, %, bar, bar)."""
        with open(path, "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(self.COLUMNS)
            for row in zip(
                self.t, self.pcsv_duty, self.sol_duty, self.p_line, self.p_eff, strict=True
            ):
                writer.writerow(
                    (
                        f"{row[0]:.2f}",
                        f"{row[1]:.3f}",
                        f"{row[2]:.3f}",
                        f"{row[3]:.4f}",
                        f"{row[4]:.4f}",
                    )
                )


class Plant:
    """The cascade actuator (MPC 10 + APC 9 states) and its two pressure transducers.

    ``step`` advances exactly one 10 ms TCU step with the given duties (%) and returns
    the sensed ``(p_line, p_eff)`` in bar: transducer lag, white noise of
    ``sensor.noise_rms_bar`` (seedable, ``noise=False`` switches it off) and a 10 ms
    sample-and-hold. After construction and after :meth:`reset` the plant is settled
    at PCSV 10 %, SOL 0 %.
    """

    STEP_S = STEP_S
    state_names = STATE_NAMES

    def __init__(
        self,
        params: PlantParams | None = None,
        oil_temp_c: float = 40.0,
        seed: int | None = None,
        noise: bool = True,
    ) -> None:
        self.params = params if params is not None else load_params()
        self.oil_temp_c = check_oil_temp(oil_temp_c)
        self.noise = noise
        self._seed = seed
        self._prm = derive(self.params, self.oil_temp_c)
        self._h_max = self.params["numerics.substep_ms"] * 1e-3
        self._noise_rms = self.params["sensor.noise_rms_bar"]
        self._period = 1.0 / self.params["apc.sol_pwm_frequency_hz"]
        self._work = np.empty((6, kernel.N_STATES))
        self.reset()

    def set_params(self, params: PlantParams) -> None:
        """Run on ``params`` from the next :meth:`step` on, without a restart.

        The kernel's parameter vector is rebuilt at the plant's oil temperature and
        ``self.params`` becomes ``params``; the state, the time, the noise stream and the
        PWM phase are kept, so a plant given back its earlier parameters continues exactly
        as if they had never changed. The fields fixed at construction (the RK4 substep
        ``numerics.substep_ms``, ``sensor.noise_rms_bar`` and ``apc.sol_pwm_frequency_hz``)
        must be unchanged: a change there raises :class:`~rig.errors.ConfigError`. A later
        :meth:`reset` settles on ``params``.
        """
        for fixed in ("numerics.substep_ms", "sensor.noise_rms_bar", "apc.sol_pwm_frequency_hz"):
            if params[fixed] != self.params[fixed]:
                raise ConfigError(
                    f"{params.source}: {fixed} is fixed when the plant is made "
                    f"({self.params[fixed]:g}), got {params[fixed]:g}"
                )
        self._prm[:] = derive(params, self.oil_temp_c)
        self.params = params

    # --- state ---
    def reset(self, pcsv_duty: float = 10.0, sol_duty: float = 0.0) -> None:
        """Back to t = 0, settled at the given duties; the noise restarts from the seed."""
        duties = (check_duty("pcsv_duty", pcsv_duty), check_duty("sol_duty", sol_duty))
        key = (self._prm.tobytes(), self._h_max, self._period, duties)
        if key not in _SETTLED:
            if len(_SETTLED) >= _SETTLED_MAX:
                _SETTLED.pop(next(iter(_SETTLED)))
            _SETTLED[key] = self._settle(*duties)
        self._x = _SETTLED[key].copy()
        self._pwm = np.array([self._period, -self._period, 0.0])
        self._k = 0
        self._rng = np.random.default_rng(self._seed)
        self._noise_buf = np.empty((0, 2))
        self._noise_pos = 0

    def _settle(self, pcsv_duty: float, sol_duty: float) -> np.ndarray:
        x = np.zeros(kernel.N_STATES)
        pwm = np.array([self._period, -SETTLE_S - self._period, 0.0])
        n = round(SETTLE_S / STEP_S)
        out = np.empty((n, 2))
        kernel.run(
            x,
            self._prm,
            pwm,
            np.full(n, pcsv_duty),
            np.full(n, sol_duty),
            -SETTLE_S,
            STEP_S,
            self._h_max,
            out,
        )
        if not np.all(np.isfinite(x)):
            raise ConfigError(f"{self.params.source}: plant does not settle with these parameters")
        return x

    @property
    def time(self) -> float:
        """Simulated time (s) since the last reset."""
        return self._k * STEP_S

    @property
    def state(self) -> dict[str, float]:
        """The 19 physical states by name (SI units)."""
        return dict(zip(STATE_NAMES, self._x[: len(STATE_NAMES)].tolist(), strict=True))

    # --- stepping ---
    def _noise(self, n: int) -> np.ndarray:
        """The next ``n`` noise pairs (bar); the same stream however the steps are batched."""
        if not self.noise or self._noise_rms == 0.0:
            return np.zeros((n, 2))
        out = np.empty((n, 2))
        filled = 0
        while filled < n:
            if self._noise_pos >= len(self._noise_buf):
                self._noise_buf = self._rng.standard_normal((1024, 2)) * self._noise_rms
                self._noise_pos = 0
            take = min(n - filled, len(self._noise_buf) - self._noise_pos)
            out[filled : filled + take] = self._noise_buf[self._noise_pos : self._noise_pos + take]
            self._noise_pos += take
            filled += take
        return out

    def step(self, pcsv_duty: float, sol_duty: float) -> tuple[float, float]:
        """Advance one 10 ms step; return the sensed (p_line, p_eff) in bar."""
        u_p = check_duty("pcsv_duty", pcsv_duty)
        u_s = check_duty("sol_duty", sol_duty)
        y_l, y_e = kernel.advance(
            self._x,
            self._prm,
            self._pwm,
            u_p,
            u_s,
            self._k * STEP_S,
            STEP_S,
            self._h_max,
            self._work,
        )
        self._k += 1
        if self.noise and self._noise_rms > 0.0:
            if self._noise_pos >= len(self._noise_buf):
                self._noise_buf = self._rng.standard_normal((1024, 2)) * self._noise_rms
                self._noise_pos = 0
            n_l, n_e = self._noise_buf[self._noise_pos].tolist()
            self._noise_pos += 1
            return y_l / BAR + n_l, y_e / BAR + n_e
        return y_l / BAR, y_e / BAR

    def run(self, pcsv_duty: np.ndarray, sol_duty: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Advance ``len(pcsv_duty)`` steps in one compiled loop, as repeated :meth:`step` would."""
        u_p = check_duties("pcsv_duty", pcsv_duty)
        u_s = check_duties("sol_duty", sol_duty)
        if u_p.shape != u_s.shape:
            raise ValueError(f"pcsv_duty has {u_p.size} samples but sol_duty has {u_s.size}")
        out = np.empty((u_p.size, 2))
        kernel.run(
            self._x, self._prm, self._pwm, u_p, u_s, self._k * STEP_S, STEP_S, self._h_max, out
        )
        self._k += u_p.size
        sensed = out / BAR + self._noise(u_p.size)
        return sensed[:, 0].copy(), sensed[:, 1].copy()


def check_duty(name: str, value: float) -> float:
    """A duty in %, clipped to 0..100; NaN or infinity is a ValueError."""
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} = {value}: must be a finite duty in %")
    return min(max(value, 0.0), 100.0)


def check_duties(name: str, values: np.ndarray) -> np.ndarray:
    arr = np.ascontiguousarray(values, dtype=float).ravel()
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: every duty must be finite (found NaN or infinity)")
    return np.clip(arr, 0.0, 100.0)


def simulate(
    pcsv_duty,
    sol_duty: np.ndarray | None = None,
    params: PlantParams | None = None,
    oil_temp_c: float = 40.0,
    seed: int | None = None,
    noise: bool = True,
) -> SimResult:
    """Run the plant over a duty trajectory on the 10 ms grid.

    ``pcsv_duty`` is either an array (then ``sol_duty`` is the other input) or a
    :class:`rig.profiles.Profile`. The plant starts settled at the first samples'
    duties; output k is the sensed pressure at the end of step k.
    """
    if sol_duty is None:
        profile = pcsv_duty
        pcsv_duty, sol_duty = profile.pcsv_duty, profile.sol_duty
    u_p = check_duties("pcsv_duty", pcsv_duty)
    u_s = check_duties("sol_duty", sol_duty)
    if u_p.size == 0:
        raise ValueError("empty duty trajectory")
    plant = Plant(params, oil_temp_c=oil_temp_c, seed=seed, noise=noise)
    plant.reset(u_p[0], u_s[0])
    p_line, p_eff = plant.run(u_p, u_s)
    t = np.arange(u_p.size) * STEP_S
    return SimResult(t, u_p, u_s, p_line, p_eff)
