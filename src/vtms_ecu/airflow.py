"""Engine load from measured air flow: calculated load or mass air flow -> BMEP.

OBD-II recordings carry no torque. The presets estimate BMEP from the air the engine breathes,
through the vehicle file, in three steps:

1. **Air mass flow** ``mdot_air_kg_s``: the mass air flow sensor (PID 0x10) directly; or, from the
   *calculated load value* (PID 0x04, SAE J1979: the air charge relative to the wide-open-throttle
   charge at standard conditions) as ``load * rho_ref * V_d * n / 2`` with the displacement
   ``V_d`` of the vehicle file, the engine speed ``n`` in rev/s and ``rho_ref`` the air density at
   25 degC and 1013 hPa (a volumetric efficiency of 1 at the reference charge).
2. **Fuel power** ``P_fuel = mdot_air / (AFR_st * lambda) * LHV`` with the stoichiometric air/fuel
   ratio and the lower heating value of the vehicle file. ``lambda`` is the excess-air ratio:
   1 for a petrol engine (closed-loop stoichiometric), 2 by default for a diesel (a mean over the
   drive; a diesel runs from about 4 at idle to 1.3 at full load, so its load peaks come out low).
3. **BMEP**: the vehicle's own fuel-power map ``[heat_input] fuel_power_kW`` over speed and BMEP is
   inverted at the measured speed, so that the model sees back the fuel power estimated in 2.
   The result is clipped to the map's lowest BMEP and the vehicle's ``full_load_bmep_bar``.
   Overrun (fuel cut-off, known from a released accelerator pedal above idle speed) gives the
   map's motoring BMEP.

The estimate is as good as the vehicle file matches the recorded car: use a file for that car.
"""

from __future__ import annotations

import numpy as np

from vtms_ecu.vehicle import Vehicle

__all__ = ["RHO_AIR_REF_KG_M3", "air_flow_from_load", "bmep_from_air_flow", "default_lambda"]

#: Dry air at 25 degC and 1013.25 hPa (the reference of SAE J1979's calculated load value).
RHO_AIR_REF_KG_M3 = 1.184


def default_lambda(vehicle: Vehicle) -> float:
    """The excess-air ratio assumed for the vehicle's fuel (see the module docstring)."""
    return 1.0 if vehicle.engine.fuel == "petrol" else 2.0


def air_flow_from_load(
    load_fraction: np.ndarray, engine_speed_rad_s: np.ndarray, vehicle: Vehicle
) -> np.ndarray:
    """Air mass flow [kg/s] from the calculated load value (0..1) and engine speed."""
    rev_per_s = np.asarray(engine_speed_rad_s, float) / (2 * np.pi)
    charge_kg = RHO_AIR_REF_KG_M3 * vehicle.engine.displacement_m3
    return np.asarray(load_fraction, float) * charge_kg * rev_per_s / 2


def bmep_from_air_flow(
    mdot_air_kg_s: np.ndarray,
    engine_speed_rad_s: np.ndarray,
    vehicle: Vehicle,
    excess_air_ratio: float | None = None,
) -> np.ndarray:
    """BMEP [Pa] by inverting the vehicle's fuel-power map at each engine speed."""
    lam = default_lambda(vehicle) if excess_air_ratio is None else excess_air_ratio
    engine = vehicle.engine
    fuel_W = (
        np.asarray(mdot_air_kg_s, float)
        / (engine.stoichiometric_afr * lam)
        * engine.fuel_lhv_J_per_kg
    )
    hi = vehicle.thermal.heat_input
    speeds = np.asarray(hi.speed_breakpoints_rad_s)
    bmeps = np.asarray(hi.bmep_breakpoints_Pa)
    table = np.asarray(hi.fuel_power_W)  # [speed][bmep]
    n = np.asarray(engine_speed_rad_s, float)
    # Fuel power of every BMEP breakpoint at each row's speed: (rows, bmep breakpoints).
    rows = np.column_stack([np.interp(n, speeds, table[:, j]) for j in range(len(bmeps))])
    # Keep the map monotonic in BMEP (it is, physically; guard against flat cells).
    rows = np.maximum.accumulate(rows, axis=1)
    # Fractional index of fuel_W in each row, then linear interpolation of BMEP.
    above = (rows < fuel_W[:, None]).sum(axis=1)
    j = np.clip(above, 1, len(bmeps) - 1)
    p_lo = rows[np.arange(len(n)), j - 1]
    p_hi = rows[np.arange(len(n)), j]
    span = np.where(p_hi > p_lo, p_hi - p_lo, 1.0)
    w = np.clip((fuel_W - p_lo) / span, 0.0, 1.0)
    bmep = bmeps[j - 1] + w * (bmeps[j] - bmeps[j - 1])
    return np.clip(bmep, bmeps[0], engine.full_load_bmep_Pa)
