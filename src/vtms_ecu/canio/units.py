"""Unit constants of the CAN edge, the one place where DBC units meet SI units.

The DBC speaks rpm, bar, km/h, degC, % and ms; everything inside vtms_ecu is SI with the unit
in the name. Glossary of the SI quantities this layer produces and consumes
(SI name, DBC signal, meaning)::

    engine_speed_rad_s               EngineSpeed                crankshaft speed [rad/s]
    bmep_Pa                          BMEP                       brake mean effective pressure [Pa]
    engine_running                   EngineRunning              combustion on [bool]
    vehicle_speed_m_s                VehicleSpeed               speed over ground [m/s]
    temp_ambient_K                   AmbientTemp                ambient air [K]
    temp_coolant_engine_out_K        CoolantTempEngineOut       measured coolant, engine out [K]
    coolant_pump_duty                CoolantPumpDuty            e-pump duty [0..1], None: mechanical
    fan_duty                         FanDuty                    radiator fan duty [0..1]
    temp_stagnant_coolant_K          StagnantCoolantTemp        modelled head-jacket coolant [K]
    temp_valve_bridge_K              ValveBridgeTemp            modelled valve-bridge metal [K]
    temp_coolant_engine_out_model_K  CoolantTempEngineOutModel  modelled coolant, engine out [K]
    temp_oil_K                       OilTempModel               modelled sump oil [K]
    loop_lag_s                       LoopLag                    lag of the real-time step [s]
    sigmas_K.<output>                <Temp>Sigma                1-sigma of a virtual temperature [K]
                                                                (a difference: K on both sides)
"""

from __future__ import annotations

import math

#: Kelvin at 0 degC; ``temp_K = temp_degC + ZERO_DEGC_K``.
ZERO_DEGC_K = 273.15
#: rpm -> rad/s.
RPM_TO_RAD_S = 2.0 * math.pi / 60.0
#: km/h -> m/s.
KMH_TO_M_S = 1.0 / 3.6
#: bar -> Pa.
BAR_TO_PA = 1.0e5
#: percent -> fraction of one.
PERCENT_TO_FRACTION = 0.01
#: milliseconds -> seconds.
MS_TO_S = 1.0e-3


def degc_to_K(temp_degC: float) -> float:
    """degC -> K."""
    return temp_degC + ZERO_DEGC_K


def K_to_degc(temp_K: float) -> float:
    """K -> degC."""
    return temp_K - ZERO_DEGC_K
