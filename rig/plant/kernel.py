"""The compiled right-hand side and integrator of the cascade actuator.

Every numba function lives in this one module on purpose: numba's on-disk
cache (``cache=True``) only notices edits to the file that defines a cached
function, so a kernel split over several files could silently run stale code.
Every function compiles with ``error_model="numpy"``: a zero divisor gives inf or NaN (which
:class:`rig.plant.Plant` reports as a plant that does not settle) instead of a
ZeroDivisionError, and the right-hand side carries no divisor checks. No ``fastmath``: it
would change the floats.

Units are SI throughout (Pa gauge, m, m/s, A, m3/s). The state vector holds the
10 MPC states, the 9 APC states and the two transducer states; the derived
parameter vector ``prm`` is built by :func:`rig.plant.model.derive` for one oil
temperature, indexed by the ``P_*`` constants below.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

ATM_PA = 101325.0

# --- state vector ---------------------------------------------------------------------------
MPC_STATE_NAMES = (
    "pcsv_current_a",
    "pcsv_poppet_position_m",
    "pcsv_poppet_velocity_m_s",
    "pilot_pressure_pa",
    "regulator_position_m",
    "regulator_velocity_m_s",
    "line_pressure_pa",
    "feed_valve_position_m",
    "feed_valve_velocity_m_s",
    "feed_pressure_pa",
)
APC_STATE_NAMES = (
    "sol_current_a",
    "sol_ball_position_m",
    "sol_ball_velocity_m_s",
    "signal_pressure_pa",
    "feedback_valve_position_m",
    "feedback_valve_velocity_m_s",
    "engaging_pressure_pa",
    "disengaging_pressure_pa",
    "clutch_piston_position_m",
)
SENSOR_STATE_NAMES = ("sensor_line_pa", "sensor_effective_pa")

(X_IP, X_XB, X_VB, X_PPIL, X_XR, X_VR, X_PL, X_XF, X_VF, X_PFD) = range(10)
(X_IS, X_XS, X_VS, X_PSIG, X_XV, X_VV, X_PE, X_PD, X_XC) = range(10, 19)
(X_YL, X_YE) = range(19, 21)
N_STATES = 21

# --- derived parameter vector (SI, at the oil temperature) ------------------------------------
PARAM_NAMES = (
    # oil and shared
    "k_orifice",  # Cd*sqrt(2/rho): Q = k_orifice*A*dp/(dp^2+pcr^2)^(1/4)
    "pcr",  # transition pressure of the regularised orifice
    "bulk_liquid",
    "air_fraction",
    "flow_force",  # steady flow-force coefficient (0.43 for sharp edges)
    "v_battery",
    "v_diode",
    "p_min",  # cavitation floor (gauge)
    # PCSV coil and bleed poppet
    "pcsv_r",
    "pcsv_l",
    "pcsv_kf",
    "pcsv_isat",
    "poppet_m",
    "poppet_k",
    "poppet_f0",
    "poppet_b",
    "poppet_seat_perimeter",
    "poppet_seat_area",
    "poppet_stroke",
    # pilot chamber
    "pilot_feed_area",
    "pilot_volume",
    "pilot_compliance",
    "pilot_leak",
    # main regulator and line
    "reg_m",
    "reg_k",
    "reg_f0",
    "reg_b",
    "reg_fc",
    "reg_feedback_area",
    "reg_pilot_area",
    "reg_width",
    "reg_overlap",
    "reg_stroke",
    "line_volume",
    "line_compliance",
    "line_leak",
    "pump_flow",
    "pump_leak",
    # solenoid-feed reducing valve and feed node
    "feed_m",
    "feed_k",
    "feed_f0",
    "feed_b",
    "feed_area",
    "feed_width",
    "feed_cut",
    "feed_overlap",
    "feed_stroke",
    "feed_volume",
    "feed_compliance",
    "feed_leak",
    # SOL coil and 3-way ball
    "sol_r",
    "sol_l",
    "sol_km",
    "sol_gap0",
    "ball_m",
    "ball_b",
    "ball_f0",
    "ball_stroke",
    "ball_seat_area",
    "ball_supply_perimeter",
    "ball_exhaust_perimeter",
    "signal_in_area",
    "signal_out_area",
    "signal_volume",
    "signal_compliance",
    # pressure-feedback valve
    "fbv_m",
    "fbv_k",
    "fbv_f0",
    "fbv_b",
    "fbv_fc",
    "fbv_signal_area",
    "fbv_feedback_area",
    "fbv_width",
    "fbv_underlap",
    "fbv_port",
    "fbv_stroke",
    # clutch
    "eng_volume",
    "eng_compliance",
    "eng_leak",
    "piston_area",
    "piston_fill_stroke",
    "piston_max_stroke",
    "return_f0",
    "return_k",
    "pack_k",
    "piston_fc",
    "piston_b",
    "dis_supply",
    "dis_feed_area",
    "dis_volume",
    "dis_compliance",
    "vent_area",
    "vent_start",
    "vent_travel",
    # sensor
    "sensor_tau",
)
N_PARAMS = len(PARAM_NAMES)
# One integer constant per name, in the order above (tests check the two agree).
(
    P_K_ORIFICE,
    P_PCR,
    P_BULK_LIQUID,
    P_AIR_FRACTION,
    P_FLOW_FORCE,
    P_V_BATTERY,
    P_V_DIODE,
    P_P_MIN,
    P_PCSV_R,
    P_PCSV_L,
    P_PCSV_KF,
    P_PCSV_ISAT,
    P_POPPET_M,
    P_POPPET_K,
    P_POPPET_F0,
    P_POPPET_B,
    P_POPPET_SEAT_PERIMETER,
    P_POPPET_SEAT_AREA,
    P_POPPET_STROKE,
    P_PILOT_FEED_AREA,
    P_PILOT_VOLUME,
    P_PILOT_COMPLIANCE,
    P_PILOT_LEAK,
    P_REG_M,
    P_REG_K,
    P_REG_F0,
    P_REG_B,
    P_REG_FC,
    P_REG_FEEDBACK_AREA,
    P_REG_PILOT_AREA,
    P_REG_WIDTH,
    P_REG_OVERLAP,
    P_REG_STROKE,
    P_LINE_VOLUME,
    P_LINE_COMPLIANCE,
    P_LINE_LEAK,
    P_PUMP_FLOW,
    P_PUMP_LEAK,
    P_FEED_M,
    P_FEED_K,
    P_FEED_F0,
    P_FEED_B,
    P_FEED_AREA,
    P_FEED_WIDTH,
    P_FEED_CUT,
    P_FEED_OVERLAP,
    P_FEED_STROKE,
    P_FEED_VOLUME,
    P_FEED_COMPLIANCE,
    P_FEED_LEAK,
    P_SOL_R,
    P_SOL_L,
    P_SOL_KM,
    P_SOL_GAP0,
    P_BALL_M,
    P_BALL_B,
    P_BALL_F0,
    P_BALL_STROKE,
    P_BALL_SEAT_AREA,
    P_BALL_SUPPLY_PERIMETER,
    P_BALL_EXHAUST_PERIMETER,
    P_SIGNAL_IN_AREA,
    P_SIGNAL_OUT_AREA,
    P_SIGNAL_VOLUME,
    P_SIGNAL_COMPLIANCE,
    P_FBV_M,
    P_FBV_K,
    P_FBV_F0,
    P_FBV_B,
    P_FBV_FC,
    P_FBV_SIGNAL_AREA,
    P_FBV_FEEDBACK_AREA,
    P_FBV_WIDTH,
    P_FBV_UNDERLAP,
    P_FBV_PORT,
    P_FBV_STROKE,
    P_ENG_VOLUME,
    P_ENG_COMPLIANCE,
    P_ENG_LEAK,
    P_PISTON_AREA,
    P_PISTON_FILL_STROKE,
    P_PISTON_MAX_STROKE,
    P_RETURN_F0,
    P_RETURN_K,
    P_PACK_K,
    P_PISTON_FC,
    P_PISTON_B,
    P_DIS_SUPPLY,
    P_DIS_FEED_AREA,
    P_DIS_VOLUME,
    P_DIS_COMPLIANCE,
    P_VENT_AREA,
    P_VENT_START,
    P_VENT_TRAVEL,
    P_SENSOR_TAU,
) = range(N_PARAMS)

VELOCITY_SCALE = 0.01  # m/s, regularisation of Coulomb friction: Fc*tanh(v/VELOCITY_SCALE)
FRICTION_FORCE_N = 2.0  # N, rounding of the clutch piston's friction dead band
PACK_CONTACT_M = 2e-5  # m, rounding of the piston's contact with the clutch pack


# --- shared laws ----------------------------------------------------------------------------
@njit(cache=True, inline="always", error_model="numpy")
def orifice(prm, area, dp):
    """Regularised orifice: turbulent sqrt law, laminar (linear) below ``pcr``."""
    pcr = prm[P_PCR]
    return prm[P_K_ORIFICE] * area * dp / math.sqrt(math.sqrt(dp * dp + pcr * pcr))


@njit(cache=True, inline="always", error_model="numpy")
def compliance(prm, volume, extra, p):
    """Chamber capacitance V/E(p) + C_extra with the aerated-oil bulk modulus."""
    pabs = max(p + ATM_PA, 0.02 * ATM_PA)
    el = prm[P_BULK_LIQUID]
    a = prm[P_AIR_FRACTION]
    e = el * (1.0 + a * ATM_PA / pabs) / (1.0 + a * ATM_PA * el / (pabs * pabs))
    return volume / e + extra


@njit(cache=True, inline="always", error_model="numpy")
def series(a1, a2):
    """Effective area of two orifices in series."""
    return a1 * a2 / math.sqrt(a1 * a1 + a2 * a2 + 1e-30)


@njit(cache=True, inline="always", error_model="numpy")
def smooth_ramp(x, width):
    """max(x, 0) with the kink rounded over ``width``."""
    return 0.5 * (x + math.sqrt(x * x + width * width))


@njit(cache=True, inline="always", error_model="numpy")
def clip(x, lo, hi):
    return lo if x < lo else (hi if x > hi else x)


@njit(cache=True, inline="always", error_model="numpy")
def stop_force(x, lo, hi, v, force):
    """Contact with a hard stop carries the force pushing into it."""
    if x <= lo and v <= 0.0 and force < 0.0:
        return 0.0
    if x >= hi and v >= 0.0 and force > 0.0:
        return 0.0
    return force


@njit(cache=True, inline="always", error_model="numpy")
def coil_di(v, r, inductance, i):
    """Coil current derivative; the freewheel diode keeps the current non-negative."""
    di = (v - r * i) / inductance
    if i <= 0.0 and di < 0.0:
        return 0.0
    return di


# --- MPC: PCSV, bleed poppet, pilot, main regulator, line, feed reducing valve ---------------
@njit(cache=True, inline="always", error_model="numpy")
def mpc_derivatives(x, prm, pcsv_u, q_feed_out, q_line_out, dx):
    """Fill ``dx`` for the MPC states. ``q_*_out`` are the APC's draws on feed and line."""
    ff = prm[P_FLOW_FORCE]
    i_p = x[X_IP]
    v_avg = pcsv_u * prm[P_V_BATTERY] - (1.0 - pcsv_u) * prm[P_V_DIODE]
    dx[X_IP] = coil_di(v_avg, prm[P_PCSV_R], prm[P_PCSV_L], i_p)
    isat = prm[P_PCSV_ISAT]
    f_mag = prm[P_PCSV_KF] * isat * math.tanh(max(i_p, 0.0) / isat)

    # normally-high bleed poppet: pilot pressure and magnet open it, the spring closes it
    p_pil = x[X_PPIL]
    xb = clip(x[X_XB], 0.0, prm[P_POPPET_STROKE])
    vb = x[X_VB]
    a_b = min(prm[P_POPPET_SEAT_PERIMETER] * xb, prm[P_POPPET_SEAT_AREA])
    q_bleed = orifice(prm, a_b, p_pil)
    force = (
        p_pil * prm[P_POPPET_SEAT_AREA]
        + f_mag
        - prm[P_POPPET_F0]
        - prm[P_POPPET_K] * xb
        - prm[P_POPPET_B] * vb
        - ff * a_b * p_pil
    )
    dx[X_XB] = vb
    dx[X_VB] = stop_force(xb, 0.0, prm[P_POPPET_STROKE], vb, force) / prm[P_POPPET_M]

    # main regulator (bleed-off): line pressure opens it, spring and pilot close it
    p_l = x[X_PL]
    xr = clip(x[X_XR], 0.0, prm[P_REG_STROKE])
    vr = x[X_VR]
    a_r = prm[P_REG_WIDTH] * max(xr - prm[P_REG_OVERLAP], 0.0)
    q_reg = orifice(prm, a_r, p_l)
    force = (
        p_l * prm[P_REG_FEEDBACK_AREA]
        - p_pil * prm[P_REG_PILOT_AREA]
        - prm[P_REG_F0]
        - prm[P_REG_K] * xr
        - prm[P_REG_B] * vr
        - prm[P_REG_FC] * math.tanh(vr / VELOCITY_SCALE)
        - ff * a_r * p_l
    )
    dx[X_XR] = vr
    dx[X_VR] = stop_force(xr, 0.0, prm[P_REG_STROKE], vr, force) / prm[P_REG_M]

    # solenoid-feed reducing valve: the spring opens line->feed, feed pressure closes it
    p_fd = x[X_PFD]
    xf = clip(x[X_XF], 0.0, prm[P_FEED_STROKE])
    vf = x[X_VF]
    a_fin = prm[P_FEED_WIDTH] * max(prm[P_FEED_CUT] - xf, 0.0)
    a_fex = prm[P_FEED_WIDTH] * max(xf - prm[P_FEED_CUT] - prm[P_FEED_OVERLAP], 0.0)
    q_fin = orifice(prm, a_fin, p_l - p_fd)
    q_fex = orifice(prm, a_fex, p_fd)
    force = (
        p_fd * prm[P_FEED_AREA]
        - prm[P_FEED_F0]
        - prm[P_FEED_K] * xf
        - prm[P_FEED_B] * vf
        + ff * a_fin * abs(p_l - p_fd)
    )
    dx[X_XF] = vf
    dx[X_VF] = stop_force(xf, 0.0, prm[P_FEED_STROKE], vf, force) / prm[P_FEED_M]

    # chambers
    q_pf = orifice(prm, prm[P_PILOT_FEED_AREA], p_fd - p_pil)
    c = compliance(prm, prm[P_PILOT_VOLUME], prm[P_PILOT_COMPLIANCE], p_pil)
    dx[X_PPIL] = (q_pf - q_bleed - prm[P_PILOT_LEAK] * p_pil + prm[P_REG_PILOT_AREA] * vr) / c
    q_pump = prm[P_PUMP_FLOW] - prm[P_PUMP_LEAK] * p_l
    c = compliance(prm, prm[P_LINE_VOLUME], prm[P_LINE_COMPLIANCE], p_l)
    dx[X_PL] = (
        q_pump - q_reg - q_fin - q_line_out - prm[P_LINE_LEAK] * p_l - prm[P_REG_FEEDBACK_AREA] * vr
    ) / c
    c = compliance(prm, prm[P_FEED_VOLUME], prm[P_FEED_COMPLIANCE], p_fd)
    dx[X_PFD] = (
        q_fin - q_fex - q_pf - q_feed_out - prm[P_FEED_LEAK] * p_fd - prm[P_FEED_AREA] * vf
    ) / c


# --- APC: SOL coil, 3-way ball, signal, pressure-feedback valve, clutch ----------------------
@njit(cache=True, inline="always", error_model="numpy")
def apc_derivatives(x, prm, sol_on, dx):
    """Fill ``dx`` for the APC states; return (feed draw, line draw) in m3/s."""
    ff = prm[P_FLOW_FORCE]
    p_fd = x[X_PFD]
    p_l = x[X_PL]
    i_s = x[X_IS]
    v_coil = prm[P_V_BATTERY] if sol_on else -prm[P_V_DIODE]
    dx[X_IS] = coil_di(v_coil, prm[P_SOL_R], prm[P_SOL_L], i_s)

    # 3-way ball: x=0 on the supply seat (signal vented), x=stroke on the exhaust seat
    stroke = prm[P_BALL_STROKE]
    xs = clip(x[X_XS], 0.0, stroke)
    vs = x[X_VS]
    gap = stroke - xs + prm[P_SOL_GAP0]
    i_pos = max(i_s, 0.0)
    f_mag = prm[P_SOL_KM] * i_pos * i_pos / (gap * gap)
    force = f_mag - max(p_fd, 0.0) * prm[P_BALL_SEAT_AREA] - prm[P_BALL_F0] - prm[P_BALL_B] * vs
    dx[X_XS] = vs
    dx[X_VS] = stop_force(xs, 0.0, stroke, vs, force) / prm[P_BALL_M]
    seat = prm[P_BALL_SEAT_AREA]
    a_in = series(min(prm[P_BALL_SUPPLY_PERIMETER] * xs, seat), prm[P_SIGNAL_IN_AREA])
    a_out = series(min(prm[P_BALL_EXHAUST_PERIMETER] * (stroke - xs), seat), prm[P_SIGNAL_OUT_AREA])
    p_sig = x[X_PSIG]
    q_sin = orifice(prm, a_in, p_fd - p_sig)
    q_sout = orifice(prm, a_out, p_sig)

    # pressure-feedback valve: signal opens line->engaging, engaging pressure and spring close it
    p_e = x[X_PE]
    xv_max = prm[P_FBV_STROKE]
    xv = clip(x[X_XV], -xv_max, xv_max)
    vv = x[X_VV]
    lap = prm[P_FBV_UNDERLAP]
    port = prm[P_FBV_PORT]
    a_vin = prm[P_FBV_WIDTH] * clip(xv + lap, 0.0, port)
    a_vex = prm[P_FBV_WIDTH] * clip(lap - xv, 0.0, port)
    q_vin = orifice(prm, a_vin, p_l - p_e)
    q_vex = orifice(prm, a_vex, p_e)
    force = (
        p_sig * prm[P_FBV_SIGNAL_AREA]
        - p_e * prm[P_FBV_FEEDBACK_AREA]
        - prm[P_FBV_F0]
        - prm[P_FBV_K] * xv
        - prm[P_FBV_B] * vv
        - prm[P_FBV_FC] * math.tanh(vv / VELOCITY_SCALE)
        - ff * (a_vin * abs(p_l - p_e) - a_vex * abs(p_e))
    )
    dx[X_XV] = vv
    dx[X_VV] = stop_force(xv, -xv_max, xv_max, vv, force) / prm[P_FBV_M]

    # massless clutch piston: seal friction as a dead band, viscous seal drag, return spring, pack
    p_d = x[X_PD]
    a_c = prm[P_PISTON_AREA]
    xc = clip(x[X_XC], 0.0, prm[P_PISTON_MAX_STROKE])
    fill = prm[P_PISTON_FILL_STROKE]
    force = (
        a_c * (p_e - p_d)
        - prm[P_RETURN_F0]
        - prm[P_RETURN_K] * xc
        - prm[P_PACK_K] * smooth_ramp(xc - fill, PACK_CONTACT_M)
    )
    excess = smooth_ramp(abs(force) - prm[P_PISTON_FC], FRICTION_FORCE_N)
    vc = math.copysign(excess, force) / prm[P_PISTON_B]
    if (xc <= 0.0 and vc < 0.0) or (xc >= prm[P_PISTON_MAX_STROKE] and vc > 0.0):
        vc = 0.0
    dx[X_XC] = vc

    c = compliance(prm, prm[P_SIGNAL_VOLUME], prm[P_SIGNAL_COMPLIANCE], p_sig)
    dx[X_PSIG] = (q_sin - q_sout - prm[P_FBV_SIGNAL_AREA] * vv) / c
    c = compliance(prm, prm[P_ENG_VOLUME] + a_c * xc, prm[P_ENG_COMPLIANCE], p_e)
    dx[X_PE] = (
        q_vin - q_vex - prm[P_ENG_LEAK] * p_e - a_c * vc + prm[P_FBV_FEEDBACK_AREA] * vv
    ) / c

    # disengaging side: fed from a low-pressure source, vented by a port the piston uncovers
    a_vent = prm[P_VENT_AREA] * clip((xc - prm[P_VENT_START]) / prm[P_VENT_TRAVEL], 0.0, 1.0)
    q_din = orifice(prm, prm[P_DIS_FEED_AREA], prm[P_DIS_SUPPLY] - p_d)
    q_vent = orifice(prm, a_vent, p_d)
    c = compliance(prm, prm[P_DIS_VOLUME] + a_c * max(fill - xc, 0.0), prm[P_DIS_COMPLIANCE], p_d)
    dx[X_PD] = (q_din - q_vent + a_c * vc) / c

    return q_sin, q_vin


@njit(cache=True, error_model="numpy")
def derivatives(x, prm, pcsv_u, sol_on, dx):
    q_feed, q_line = apc_derivatives(x, prm, sol_on, dx)
    mpc_derivatives(x, prm, pcsv_u, q_feed, q_line, dx)
    tau = prm[P_SENSOR_TAU]
    dx[X_YL] = (x[X_PL] - x[X_YL]) / tau
    dx[X_YE] = (x[X_PE] - x[X_PD] - x[X_YE]) / tau


# --- integrator -----------------------------------------------------------------------------
@njit(cache=True, inline="always", error_model="numpy")
def _stop(x, ix, iv, lo, hi):
    if x[ix] <= lo:
        x[ix] = lo
        if x[iv] < 0.0:
            x[iv] = 0.0
    elif x[ix] >= hi:
        x[ix] = hi
        if x[iv] > 0.0:
            x[iv] = 0.0


@njit(cache=True, error_model="numpy")
def project(x, prm):
    """Hard stops by projection: clamp positions, zero outward velocities, floor pressures."""
    x[X_IP] = max(x[X_IP], 0.0)
    x[X_IS] = max(x[X_IS], 0.0)
    _stop(x, X_XB, X_VB, 0.0, prm[P_POPPET_STROKE])
    _stop(x, X_XR, X_VR, 0.0, prm[P_REG_STROKE])
    _stop(x, X_XF, X_VF, 0.0, prm[P_FEED_STROKE])
    _stop(x, X_XS, X_VS, 0.0, prm[P_BALL_STROKE])
    _stop(x, X_XV, X_VV, -prm[P_FBV_STROKE], prm[P_FBV_STROKE])
    x[X_XC] = clip(x[X_XC], 0.0, prm[P_PISTON_MAX_STROKE])
    p_min = prm[P_P_MIN]
    for k in (X_PPIL, X_PL, X_PFD, X_PSIG, X_PE, X_PD):
        if x[k] < p_min:
            x[k] = p_min


@njit(cache=True, error_model="numpy")
def rk4_step(x, prm, pcsv_u, sol_on, h, k1, k2, k3, k4, xt, k1_ready):
    """One classical RK4 step of size ``h`` (no projection); ``k1_ready``: ``k1`` already
    holds the derivatives at ``x`` with these inputs."""
    m = x.shape[0]
    if not k1_ready:
        derivatives(x, prm, pcsv_u, sol_on, k1)
    for j in range(m):
        xt[j] = x[j] + 0.5 * h * k1[j]
    derivatives(xt, prm, pcsv_u, sol_on, k2)
    for j in range(m):
        xt[j] = x[j] + 0.5 * h * k2[j]
    derivatives(xt, prm, pcsv_u, sol_on, k3)
    for j in range(m):
        xt[j] = x[j] + h * k3[j]
    derivatives(xt, prm, pcsv_u, sol_on, k4)
    for j in range(m):
        x[j] += h / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])


@njit(cache=True, inline="always", error_model="numpy")
def _fraction(before, after, lo, hi):
    """Fraction of a step at which a coordinate moving from ``before`` to ``after`` meets a stop."""
    if before > lo and after < lo:
        return (before - lo) / (before - after)
    if before < hi and after > hi:
        return (hi - before) / (after - before)
    return 1.0


@njit(cache=True, error_model="numpy")
def crossing(before, after, prm):
    """Earliest fraction of the step at which any body reaches a hard stop (1.0: none)."""
    big = 1e30
    theta = _fraction(before[X_IP], after[X_IP], 0.0, big)
    theta = min(theta, _fraction(before[X_IS], after[X_IS], 0.0, big))
    theta = min(theta, _fraction(before[X_XB], after[X_XB], 0.0, prm[P_POPPET_STROKE]))
    theta = min(theta, _fraction(before[X_XR], after[X_XR], 0.0, prm[P_REG_STROKE]))
    theta = min(theta, _fraction(before[X_XF], after[X_XF], 0.0, prm[P_FEED_STROKE]))
    theta = min(theta, _fraction(before[X_XS], after[X_XS], 0.0, prm[P_BALL_STROKE]))
    theta = min(theta, _fraction(before[X_XV], after[X_XV], -prm[P_FBV_STROKE], prm[P_FBV_STROKE]))
    theta = min(theta, _fraction(before[X_XC], after[X_XC], 0.0, prm[P_PISTON_MAX_STROKE]))
    return theta


MAX_SPLITS = 4


@njit(cache=True, error_model="numpy")
def rk4_segment(x, prm, pcsv_u, sol_on, duration, h_max, k1, k2, k3, k4, xt, before):
    """Integrate ``duration`` seconds with constant inputs in equal RK4 substeps <= ``h_max``.

    A substep that carries a body into a hard stop is redone up to the (linearly
    interpolated) moment of contact, projected, and continued from there, so impacts
    do not cost the first-order error of projecting at the end of the whole substep.
    The redone substep starts from the same state as the rejected one and reuses its
    first stage. ``k1`` .. ``before``: work vectors of the state's length.
    """
    if duration <= 0.0:
        return
    n = int(math.ceil(duration / h_max - 1e-9))  # noqa: RUF046 - an int under numba too
    h = duration / n
    m = x.shape[0]
    for _ in range(n):
        left = h
        splits = 0
        while left > 0.0:
            for j in range(m):
                before[j] = x[j]
            rk4_step(x, prm, pcsv_u, sol_on, left, k1, k2, k3, k4, xt, False)
            theta = crossing(before, x, prm)
            if theta < 1.0 and splits < MAX_SPLITS and theta * left > 1e-3 * h:
                for j in range(m):
                    x[j] = before[j]
                dt = theta * left
                rk4_step(x, prm, pcsv_u, sol_on, dt, k1, k2, k3, k4, xt, True)
                left -= dt
                splits += 1
            else:
                left = 0.0
            project(x, prm)


@njit(cache=True, error_model="numpy")
def advance(x, prm, pwm, pcsv_duty, sol_duty, t0, step, h_max, work):
    """Advance one TCU step [t0, t0+step) and return the transducer outputs (Pa).

    ``pwm`` = [period, start of the current period, latched duty (0..1)]: the SOL
    driver latches the commanded duty once per PWM period, at the period start,
    and switches the coil on for duty*period. Segments end exactly at the edges.
    """
    pcsv_u = pcsv_duty / 100.0
    k1, k2, k3, k4, xt, before = work[0], work[1], work[2], work[3], work[4], work[5]
    t = t0
    t_end = t0 + step
    eps = 1e-12
    while t < t_end - eps:
        period = pwm[0]
        if t >= pwm[1] + period - eps:
            pwm[1] += period
            pwm[2] = sol_duty / 100.0
        on_end = pwm[1] + pwm[2] * period
        sol_on = t < on_end - eps
        seg_end = min(on_end, t_end) if sol_on else min(pwm[1] + period, t_end)
        rk4_segment(x, prm, pcsv_u, sol_on, seg_end - t, h_max, k1, k2, k3, k4, xt, before)
        t = seg_end
    return x[X_YL], x[X_YE]


@njit(cache=True, error_model="numpy")
def run(x, prm, pwm, pcsv_duty, sol_duty, t0, step, h_max, out):
    """Advance ``len(pcsv_duty)`` steps; ``out[k]``: the transducer outputs (Pa) after step k."""
    work = np.empty((6, x.shape[0]))
    for k in range(pcsv_duty.shape[0]):
        yl, ye = advance(x, prm, pwm, pcsv_duty[k], sol_duty[k], t0 + k * step, step, h_max, work)
        out[k, 0] = yl
        out[k, 1] = ye
