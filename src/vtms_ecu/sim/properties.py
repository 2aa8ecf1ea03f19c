"""Fluid properties and heat-transfer laws of the plant (SI units, numpy arrays or floats).

Coolant is a 50/50 water/ethylene-glycol mixture, oil a 5W-30, gas the cylinder charge. The
film laws are the textbook ones: Dittus-Boelter for turbulent forced convection in a passage,
a laminar floor, natural convection from a heated surface (Churchill-type blend with the forced
part), and nucleate boiling once the wall exceeds the saturation temperature at the system
pressure (a Rohsenow-type cubic in the wall superheat).

Sources of the numbers (typical handbook values, rounded): 50/50 EG viscosity 3.8 mPa s at
20 degC and 0.75 mPa s at 100 degC, k 0.40 W/(m K), boiling point +7 K over water at the same
pressure (ASHRAE Handbook Fundamentals, glycol tables); 5W-30 kinematic viscosity 64 mm2/s at
40 degC and 11 mm2/s at 100 degC (SAE J300 grade window) through the Walther relation
(ASTM D341); water saturation from the Antoine equation (NIST constants, 99-374 degC).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
ArrayLike = FloatArray | float

ZERO_DEGC_K = 273.15
GRAVITY_M_S2 = 9.80665

# --- 50/50 water/ethylene glycol ---------------------------------------------------------
COOLANT_DENSITY_KG_M3 = 1042.0  # at 80 degC
COOLANT_CP_J_PER_KGK = 3480.0  # at 80 degC
COOLANT_K_W_PER_MK = 0.40
COOLANT_BETA_1_PER_K = 6.5e-4
_COOLANT_MU_100C_PA_S = 0.75e-3
_COOLANT_ANDRADE_K = 2217.0  # ln(mu20/mu100) / (1/293.15 - 1/373.15)
GLYCOL_BOILING_RISE_K = 7.0

# --- 5W-30 engine oil ----------------------------------------------------------------------
OIL_DENSITY_KG_M3 = 845.0
OIL_CP_J_PER_KGK = 2150.0
OIL_K_W_PER_MK = 0.135
_OIL_NU_MM2_S = ((313.15, 64.0), (373.15, 11.0))

# --- air and cylinder gas --------------------------------------------------------------------
AIR_CP_J_PER_KGK = 1007.0
AIR_R_J_PER_KGK = 287.0
GAS_CP_J_PER_KGK = 1150.0  # lean diesel exhaust, 600-900 K


def coolant_viscosity_Pa_s(temp_K: ArrayLike) -> ArrayLike:
    """Dynamic viscosity of 50/50 EG, Andrade form through 20 and 100 degC."""
    t = np.maximum(temp_K, 240.0)
    return _COOLANT_MU_100C_PA_S * np.exp(_COOLANT_ANDRADE_K * (1.0 / t - 1.0 / 373.15))


def _walther_constants() -> tuple[float, float]:
    (t1, n1), (t2, n2) = _OIL_NU_MM2_S
    y1, y2 = np.log10(np.log10(n1 + 0.7)), np.log10(np.log10(n2 + 0.7))
    b = (y1 - y2) / (np.log10(t2) - np.log10(t1))
    return float(y1 + b * np.log10(t1)), float(b)


_WALTHER_A, _WALTHER_B = _walther_constants()


def oil_kinematic_viscosity_m2_s(temp_K: ArrayLike) -> ArrayLike:
    """Kinematic viscosity of the oil: Walther, log log (nu + 0.7) = A - B log T (nu in mm2/s)."""
    t = np.clip(temp_K, 230.0, 450.0)
    nu_mm2_s = 10.0 ** (10.0 ** (_WALTHER_A - _WALTHER_B * np.log10(t))) - 0.7
    return nu_mm2_s * 1e-6


def oil_nu_scalar_m2_s(temp_K: float) -> float:
    """:func:`oil_kinematic_viscosity_m2_s` for one float (the plant's inner loop)."""
    t = min(max(temp_K, 230.0), 450.0)
    return float((10.0 ** (10.0 ** (_WALTHER_A - _WALTHER_B * math.log10(t))) - 0.7) * 1e-6)


def gas_viscosity_Pa_s(temp_K: ArrayLike) -> ArrayLike:
    """Dynamic viscosity of air-like combustion gas, a power law fitted to 400-1200 K."""
    return 3.3e-7 * np.power(temp_K, 0.7)


def gas_conductivity_W_per_mK(temp_K: ArrayLike) -> ArrayLike:
    return 2.9e-4 * np.power(temp_K, 0.78)


def saturation_temperature_K(pressure_Pa: ArrayLike) -> ArrayLike:
    """Boiling point of the coolant at an absolute pressure: water (Antoine) + the glycol rise."""
    p_mmhg = np.asarray(pressure_Pa) / 133.322
    t_c = 1810.94 / (8.14019 - np.log10(p_mmhg)) - 244.485
    return t_c + ZERO_DEGC_K + GLYCOL_BOILING_RISE_K


def forced_htc_W_per_m2K(
    mdot_kg_s: ArrayLike, temp_K: ArrayLike, flow_area_m2: ArrayLike, hydraulic_d_m: ArrayLike
) -> ArrayLike:
    """Coolant film coefficient in a passage: Dittus-Boelter (heating), laminar Nu 4.36 floor."""
    mu = coolant_viscosity_Pa_s(temp_K)
    re = np.abs(mdot_kg_s) * hydraulic_d_m / (flow_area_m2 * mu)
    pr = mu * COOLANT_CP_J_PER_KGK / COOLANT_K_W_PER_MK
    nu = np.maximum(0.023 * re**0.8 * pr**0.4, 4.36)
    return nu * COOLANT_K_W_PER_MK / hydraulic_d_m


def natural_htc_W_per_m2K(wall_K: ArrayLike, fluid_K: ArrayLike, length_m: ArrayLike) -> ArrayLike:
    """Natural convection of the coolant at a heated wall, Nu = 0.54 Ra^(1/4) (laminar plate)."""
    film = 0.5 * (np.asarray(wall_K) + fluid_K)
    mu = coolant_viscosity_Pa_s(film)
    nu = mu / COOLANT_DENSITY_KG_M3
    alpha = COOLANT_K_W_PER_MK / (COOLANT_DENSITY_KG_M3 * COOLANT_CP_J_PER_KGK)
    dt = np.abs(np.asarray(wall_K) - fluid_K) + 0.1
    ra = GRAVITY_M_S2 * COOLANT_BETA_1_PER_K * dt * np.power(length_m, 3) / (nu * alpha)
    return 0.54 * ra**0.25 * COOLANT_K_W_PER_MK / length_m


# g beta / (nu alpha) without the viscosity: Ra = this * dT * L^3 / mu
_RA_COEFF = (
    GRAVITY_M_S2
    * COOLANT_BETA_1_PER_K
    * COOLANT_DENSITY_KG_M3**2
    * COOLANT_CP_J_PER_KGK
    / COOLANT_K_W_PER_MK
)

#: Nucleate boiling q = K (T_wall - T_sat)^3 [W/m2]: about 0.1 MW/m2 at 15 K superheat for a
#: glycol mixture (a third of water's, Rohsenow with C_sf ~ 0.013).
NUCLEATE_K_W_PER_M2K3 = 30.0


def film_htc_W_per_m2K(
    mdot_kg_s: ArrayLike,
    wall_K: ArrayLike,
    fluid_K: ArrayLike,
    flow_area_m2: ArrayLike,
    hydraulic_d_m: ArrayLike,
    length_m: ArrayLike,
    saturation_K: float,
) -> ArrayLike:
    """Effective wall-to-coolant coefficient: forced and natural blended (cubes added), plus
    nucleate boiling where the wall is above saturation, as an equivalent h on (T_w - T_f)."""
    wall = np.asarray(wall_K)
    mu_f = coolant_viscosity_Pa_s(fluid_K)
    re = np.abs(mdot_kg_s) * hydraulic_d_m / (flow_area_m2 * mu_f)
    pr = mu_f * (COOLANT_CP_J_PER_KGK / COOLANT_K_W_PER_MK)
    nu_f = np.maximum(0.023 * re**0.8 * pr**0.4, 4.36)
    h_f = nu_f * COOLANT_K_W_PER_MK / hydraulic_d_m
    mu_w = coolant_viscosity_Pa_s(0.5 * (wall + fluid_K))
    d_t = np.abs(wall - fluid_K) + 0.1
    ra = _RA_COEFF * d_t * np.power(length_m, 3) / mu_w
    h_n = 0.54 * ra**0.25 * COOLANT_K_W_PER_MK / length_m
    h = np.cbrt(h_f**3 + h_n**3)
    superheat = np.maximum(wall - saturation_K, 0.0)
    drive = np.maximum(wall - fluid_K, 1.0)
    return h + NUCLEATE_K_W_PER_M2K3 * superheat**3 / drive


def oil_film_htc_W_per_m2K(
    temp_K: ArrayLike, velocity_m_s: ArrayLike, length_m: float
) -> ArrayLike:
    """Oil on a wall (sump pan, splash): laminar flat plate, Nu = 0.664 Re^0.5 Pr^(1/3), floor 2."""
    nu = oil_kinematic_viscosity_m2_s(temp_K)
    re = np.maximum(velocity_m_s, 1e-3) * length_m / nu
    pr = nu * OIL_DENSITY_KG_M3 * OIL_CP_J_PER_KGK / OIL_K_W_PER_MK
    return np.maximum(0.664 * re**0.5 * pr ** (1 / 3), 2.0) * OIL_K_W_PER_MK / length_m


def outer_htc_W_per_m2K(air_speed_m_s: ArrayLike, forced_coeff: float) -> ArrayLike:
    """Engine outer surface to under-hood air: natural convection and radiation (~9 W/(m2 K) at
    60-100 K over ambient, emissivity ~0.8) plus a forced part c * v^0.8."""
    return 9.0 + forced_coeff * np.power(np.maximum(air_speed_m_s, 0.0), 0.8)
