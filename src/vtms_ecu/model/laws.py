"""Component laws of the network in plain floats: the scalar part of each model step.

Each is a pure function of floats and flattened parameter tuples (the model builds the tuples
once): math-module arithmetic costs a fraction of the same on 0-d numpy arrays, and these run
once per step on the real-time path.
"""

from __future__ import annotations

import math
from bisect import bisect_right

from vtms_ecu.model.params import ThermostatParams, interp1


def friction_W(k: tuple[float, ...], speed_rad_s: float, temp_oil_K: float) -> float:
    """Friction heat: FMEP(speed) at warm oil, raised by the oil's viscosity when cold.

    k = (FMEP a, b, c [Pa, per krpm, per krpm^2], Vogel b, a, c, viscosity at the reference
    oil temperature, viscosity exponent, cold-factor cap, scale, displacement [m3]).
    """
    a, b, c, vb, va, vc, nu_ref, exponent, max_factor, scale, displacement_m3 = k
    n_krpm = speed_rad_s * (60.0 / (2000.0 * math.pi))
    fmep_warm = a + b * n_krpm + c * n_krpm * n_krpm
    ratio = math.exp(va + vb / max(temp_oil_K - vc, 1.0)) / nu_ref
    factor: float = ratio**exponent
    if factor > max_factor:
        factor = max_factor
    fmep = max(fmep_warm, 0.0) * factor * scale
    return fmep * displacement_m3 * speed_rad_s / (4.0 * math.pi)


def thermostat_step(
    pellet_K: float, opening: float, temp_coolant_K: float, dt_s: float, th: ThermostatParams
) -> tuple[float, float]:
    """The wax thermostat over one step: (pellet temperature, opening) after it.

    The pellet lags the coolant around it as a first-order element (exact for a constant
    coolant temperature over the step). The opening moves along the heating curve while the
    pellet warms beyond it, along the cooling curve while it cools below it, and stays where
    it is in between: the hysteresis band of a real wax element.
    """
    pellet = temp_coolant_K + (pellet_K - temp_coolant_K) * math.exp(-dt_s / th.time_constant_s)
    lower = interp1(pellet, th.heating_temps_K, th.heating_opening)
    upper = interp1(pellet, th.cooling_temps_K, th.cooling_opening)
    return pellet, min(max(opening, lower), upper)


def radiator_conductance_W_per_K(k: tuple[float, ...], m_coolant: float, m_air: float) -> float:
    """Conductance from the radiator node to the air that reproduces epsilon-NTU.

    The node is a mixing cell at the radiator's outlet temperature. With inflow capacity rate
    C_c and epsilon-NTU duty Q = eps * C_min * (T_in - T_air), the steady state of the cell
    gives G = eps * C_min * C_c / (C_c - eps * C_min). Cross-flow, both fluids unmixed.
    """
    cp_coolant, cp_air, ua_air_ref, mdot_air_ref, air_exp, ua_cool_ref, mdot_cool_ref, cool_exp = k
    c_cool = m_coolant * cp_coolant
    c_air = m_air * cp_air
    if c_cool <= 1e-9 or c_air <= 1e-9:
        return 0.0
    ua_air = ua_air_ref * (m_air / mdot_air_ref) ** air_exp
    ua_cool = ua_cool_ref * (m_coolant / mdot_cool_ref) ** cool_exp
    ua = 1.0 / (1.0 / ua_air + 1.0 / ua_cool)
    c_min, c_max = (c_cool, c_air) if c_cool < c_air else (c_air, c_cool)
    ntu = ua / c_min
    cr = c_min / c_max
    eps = 1.0 - math.exp((ntu**0.22 / cr) * (math.exp(-cr * ntu**0.78) - 1.0))
    eps = min(eps, 0.999)
    denominator = c_cool - eps * c_min
    return eps * c_min * c_cool / max(denominator, 1e-3 * c_cool)


def flame_face_split(
    k: tuple[float, float, float, float, float],
    split: tuple[tuple[int, float, bool], ...],
    speed_rad_s: float,
    bmep_Pa: float,
) -> tuple[tuple[int, float], ...]:
    """The wall heat's split at an operating point under the split law (params.SplitLaw).

    k = (speed exponent, load exponent, reference speed [rad/s], pressure offset P0 [Pa],
    reference BMEP + P0 [Pa]); `split` holds (node, share, scaled by the law). The flame
    face's shares are multiplied by the law's factor and all renormalised to sum to one.
    """
    a, b, speed_ref, p0, load_ref = k
    load = bmep_Pa + p0
    factor = (speed_rad_s / speed_ref) ** a * (max(load, 0.1 * p0) / load_ref) ** b
    scaled = [(node, share * factor if on else share) for node, share, on in split]
    total = 0.0
    for _, share in scaled:
        total += share
    return tuple((node, share / total) for node, share in scaled)


def interp2(
    xs: tuple[float, ...],
    ys: tuple[float, ...],
    t1: tuple[tuple[float, ...], ...],
    t2: tuple[tuple[float, ...], ...],
    x: float,
    y: float,
) -> tuple[float, float]:
    """Bilinear interpolation of two [x][y] tables on the same grid, clamped to its edges."""
    i = _segment(xs, x)
    j = _segment(ys, y)
    tx = min(max((x - xs[i]) / (xs[i + 1] - xs[i]), 0.0), 1.0)
    ty = min(max((y - ys[j]) / (ys[j + 1] - ys[j]), 0.0), 1.0)
    k = j + 1
    r0, r1 = t1[i], t1[i + 1]
    low = r0[j] + ty * (r0[k] - r0[j])
    high = r1[j] + ty * (r1[k] - r1[j])
    s0, s1 = t2[i], t2[i + 1]
    low2 = s0[j] + ty * (s0[k] - s0[j])
    high2 = s1[j] + ty * (s1[k] - s1[j])
    return low + tx * (high - low), low2 + tx * (high2 - low2)


def _segment(xs: tuple[float, ...], x: float) -> int:
    i = bisect_right(xs, x) - 1
    return 0 if i < 0 else (len(xs) - 2 if i > len(xs) - 2 else i)
