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


# --- unit strings of a user's DBC -------------------------------------------------------------
#
# A DBC names units in free text. Each spelling below is one that real DBC/KCD/ARXML files use;
# an unknown spelling is an error naming the signal (never a silent 1:1). Each unit belongs to
# one quantity; SI = value * factor + offset.

#: Quantity -> its SI unit (the suffix of the SI names).
QUANTITY_SI_UNIT: dict[str, str] = {
    "angular_speed": "rad/s",
    "speed": "m/s",
    "temperature": "K",
    "fraction": "1",
    "pressure": "Pa",
    "torque": "Nm",
    "mass_flow": "kg/s",
    "time": "s",
}

_DEGF_FACTOR = 5.0 / 9.0
_RPM = ("angular_speed", RPM_TO_RAD_S, 0.0)
_DEGC = ("temperature", 1.0, ZERO_DEGC_K)
_DEGF = ("temperature", _DEGF_FACTOR, ZERO_DEGC_K - 32.0 * _DEGF_FACTOR)

#: Unit spelling -> (quantity, factor, offset) to SI.
DBC_UNITS: dict[str, tuple[str, float, float]] = {
    **dict.fromkeys(("rpm", "1/min", "r/min", "rev/min", "min-1", "u/min"), _RPM),
    "rad/s": ("angular_speed", 1.0, 0.0),
    **dict.fromkeys(("km/h", "kph", "kmh", "km/hr"), ("speed", KMH_TO_M_S, 0.0)),
    "m/s": ("speed", 1.0, 0.0),
    "mph": ("speed", 0.44704, 0.0),
    **dict.fromkeys(("degC", "°C", "deg C", "degc", "C", "Celsius"), _DEGC),
    **dict.fromkeys(("degF", "°F", "deg F", "degf", "F"), _DEGF),
    "K": ("temperature", 1.0, 0.0),
    "%": ("fraction", PERCENT_TO_FRACTION, 0.0),
    "1": ("fraction", 1.0, 0.0),
    "bar": ("pressure", BAR_TO_PA, 0.0),
    "mbar": ("pressure", 100.0, 0.0),
    "hPa": ("pressure", 100.0, 0.0),
    "kPa": ("pressure", 1.0e3, 0.0),
    "Pa": ("pressure", 1.0, 0.0),
    "MPa": ("pressure", 1.0e6, 0.0),
    "psi": ("pressure", 6894.757293168, 0.0),
    **dict.fromkeys(("Nm", "N.m", "N*m", "N·m", "N m"), ("torque", 1.0, 0.0)),
    "g/s": ("mass_flow", 1.0e-3, 0.0),
    "kg/s": ("mass_flow", 1.0, 0.0),
    "kg/h": ("mass_flow", 1.0 / 3600.0, 0.0),
    "ms": ("time", MS_TO_S, 0.0),
    "s": ("time", 1.0, 0.0),
}  # fmt: skip


class UnitError(ValueError):
    """A unit string that is unknown or of another quantity (the caller names the signal)."""


def si_conversion(unit: str, quantity: str) -> tuple[float, float]:
    """``(factor, offset)`` with ``SI = value * factor + offset`` for ``unit`` of ``quantity``.

    UnitError for a unit not in :data:`DBC_UNITS` or one that measures another quantity.
    """
    entry = DBC_UNITS.get(unit.strip())
    if entry is None:
        raise UnitError(
            f"unknown unit {unit!r} (known for {quantity}: {', '.join(units_of(quantity))})"
        )
    kind, factor, offset = entry
    if kind != quantity:
        raise UnitError(
            f"unit {unit!r} measures {kind.replace('_', ' ')}, not {quantity.replace('_', ' ')}"
        )
    return factor, offset


def units_of(quantity: str) -> list[str]:
    """The unit spellings of one quantity."""
    return [unit for unit, entry in DBC_UNITS.items() if entry[0] == quantity]
