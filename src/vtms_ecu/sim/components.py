"""Cooling-circuit components of the plant: wax thermostat, pumps, radiator, fan (pure laws).

- Wax thermostat: the pellet warms towards the outlet coolant through a flow-dependent film;
  its wax melts over a range (latent heat as an apparent capacity), the valve lift follows the
  melted fraction through a friction dead band (the hysteresis). Opening 88 degC, fully open
  103 degC (a typical 88-89 degC diesel thermostat, 8-10 mm lift over ~15 K).
- Coolant pump: centrifugal, head ~ n^2, against the engine's passages in series with the
  parallel branches; the thermostat's main valve opens the radiator branch while its bypass
  disc closes the bypass. 100 l/min at 3000 rpm with the thermostat open; with the pump
  standing a weak thermosiphon through the bypass.
- Oil pump: positive displacement, 9.6 l/min per 1000 rpm, relief valve at 45 l/min.
- Radiator: four segments along the coolant path, each a cross-flow (both fluids unmixed)
  epsilon-NTU element on its share of the face; air-side UA ~ v^0.55 (louvred fins),
  coolant side ~ mdot^0.8 with a laminar floor.
- Fan: switched by the engine controller on the outlet coolant (on 101 degC, off 95 degC).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .properties import AIR_CP_J_PER_KGK, COOLANT_CP_J_PER_KGK, COOLANT_DENSITY_KG_M3, ZERO_DEGC_K


@dataclass(frozen=True)
class PlantParams:
    """The tunable physics of the circuit; effects that change the plant's build replace these."""

    thermostat_start_K: float = ZERO_DEGC_K + 88.0
    thermostat_full_K: float = ZERO_DEGC_K + 103.0
    thermostat_dead_band: float = 0.12  # of full lift: ~1.7 K of hysteresis
    pellet_capacity_J_per_K: float = 8.0
    wax_latent_J: float = 1000.0  # 5 g of wax at ~200 kJ/kg
    radiator_ua_air_W_per_K: float = 1600.0  # whole core at 5 m/s face velocity
    radiator_ua_coolant_W_per_K: float = 4000.0  # at 1.2 kg/s
    radiator_fouling_m2K_per_W: float = 0.0  # extra resistance, per m2 of the 6 m2 air side
    radiator_face_m2: float = 0.38
    ram_factor: float = 0.22  # face velocity / vehicle speed
    fan_face_speed_m_s: float = 3.2
    fan_on_K: float = ZERO_DEGC_K + 101.0
    fan_off_K: float = ZERO_DEGC_K + 95.0
    outer_forced_coeff: float = 3.0  # W/(m2 K) per (m/s)^0.8 of under-hood air
    underhood_air_factor: float = 0.12  # under-hood air speed / vehicle speed
    pump_flow_per_rad_m3: float = 6.7e-6
    oil_flow_per_rad_m3: float = 1.53e-6
    oil_relief_m3_s: float = 7.5e-4
    cap_pressure_Pa: float = 1.4e5  # expansion-tank cap, gauge


# Branch conductances of the pump's parallel paths (relative; engine passages = 1).
_K_RADIATOR, _K_BYPASS, _K_BYPASS_LEAK, _K_HEATER, _K_DEGAS = 1.0, 0.45, 0.03, 0.25, 0.02


def wax_step(
    pellet_K: float,
    lift: float,
    coolant_K: float,
    mdot_kg_s: float,
    dt_s: float,
    p: PlantParams,
) -> tuple[float, float]:
    """Advance the pellet temperature (exactly, for a frozen film) and the valve lift."""
    span = p.thermostat_full_K - p.thermostat_start_K
    melting = p.thermostat_start_K - 2.0 <= pellet_K <= p.thermostat_full_K + 2.0
    capacity = p.pellet_capacity_J_per_K + (p.wax_latent_J / (span + 4.0) if melting else 0.0)
    g = 0.5 + 2.5 * (max(mdot_kg_s, 0.0) / 1.0) ** 0.6
    pellet_K = coolant_K + (pellet_K - coolant_K) * math.exp(-g * dt_s / capacity)
    x = min(max((pellet_K - p.thermostat_start_K) / span, 0.0), 1.0)
    melted = x * x * (3.0 - 2.0 * x)
    band = p.thermostat_dead_band
    lift = min(max(lift, melted - band / 2), melted + band / 2)
    return pellet_K, min(max(lift, 0.0), 1.0)


def coolant_flows(engine_speed_rad_s: float, lift: float, p: PlantParams) -> dict[str, float]:
    """Mass flows [kg/s] of the pump and of each branch for a thermostat lift 0..1."""
    k_rad = _K_RADIATOR * lift
    k_byp = _K_BYPASS * (1.0 - lift) ** 2 + _K_BYPASS_LEAK
    k_tot = k_rad + k_byp + _K_HEATER + _K_DEGAS
    q = p.pump_flow_per_rad_m3 * max(engine_speed_rad_s, 0.0) / math.sqrt(1.0 + 1.0 / k_tot**2)
    m = q * COOLANT_DENSITY_KG_M3
    return {
        "main": m,
        "radiator": m * k_rad / k_tot,
        "bypass": m * k_byp / k_tot,
        "heater": m * _K_HEATER / k_tot,
        "degas": m * _K_DEGAS / k_tot,
    }


def thermosiphon_kg_s(outlet_K: float, pump_K: float) -> float:
    """Buoyant circulation through engine and bypass with the pump standing (~2 g/s at 10 K)."""
    return 2e-3 * math.sqrt(max(outlet_K - pump_K, 0.0) / 10.0)


def oil_flow_kg_s(engine_speed_rad_s: float, p: PlantParams, density: float) -> float:
    return min(p.oil_flow_per_rad_m3 * max(engine_speed_rad_s, 0.0), p.oil_relief_m3_s) * density


def radiator_air_kg_s(
    vehicle_speed_m_s: float, fan_on: bool, air_density: float, p: PlantParams
) -> float:
    """Air through the core: ram and fan added in quadrature, a natural draught floor."""
    v = math.sqrt(
        (p.ram_factor * vehicle_speed_m_s) ** 2 + (p.fan_face_speed_m_s * fan_on) ** 2 + 0.15**2
    )
    return air_density * p.radiator_face_m2 * v


def crossflow_effectiveness(ntu: float, cr: float) -> float:
    """Cross-flow, both fluids unmixed (the usual closed approximation)."""
    if ntu <= 0.0:
        return 0.0
    if cr < 1e-9:
        return 1.0 - math.exp(-ntu)
    return 1.0 - math.exp((ntu**0.22 / cr) * (math.exp(-cr * ntu**0.78) - 1.0))


def radiator_segment_W_per_K(
    mdot_coolant: float, mdot_air: float, air_density: float, p: PlantParams, segments: int
) -> float:
    """epsilon * C_min of one segment: heat = this * (T_coolant_in - T_air_in)."""
    c_c = mdot_coolant * COOLANT_CP_J_PER_KGK
    if c_c <= 0.0:
        return 0.0
    v_face = mdot_air / (air_density * p.radiator_face_m2)
    ua_air = p.radiator_ua_air_W_per_K * (v_face / 5.0) ** 0.55
    ua_c = max(p.radiator_ua_coolant_W_per_K * (mdot_coolant / 1.2) ** 0.8, 500.0)
    ua = 1.0 / (1.0 / ua_air + 1.0 / ua_c + p.radiator_fouling_m2K_per_W / 6.0) / segments
    c_a = mdot_air * AIR_CP_J_PER_KGK / segments
    c_min, c_max = min(c_c, c_a), max(c_c, c_a)
    return crossflow_effectiveness(ua / c_min, c_min / c_max) * c_min


def system_pressure_Pa(mean_coolant_K: float, ambient_Pa: float, p: PlantParams) -> float:
    """Sealed circuit: the gauge pressure rises with the coolant's expansion up to the cap."""
    rise = np.clip((mean_coolant_K - (ZERO_DEGC_K + 20.0)) / 90.0, 0.0, 1.0)
    return ambient_Pa + float(rise) * p.cap_pressure_Pa
