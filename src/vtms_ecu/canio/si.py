"""DBC units <-> SI units for the physical contract signals, converted exactly once, here.

:func:`si_inputs` turns decoded DBC values into SI-named quantities; :func:`to_dbc` goes the
other way and groups the result by message, ready for :class:`~vtms_ecu.canio.codec.FrameEncoder`.
The SI names are listed in the glossary of :mod:`vtms_ecu.canio.units`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

from .dbc import CONTRACT_SIGNALS, COOLANT_PUMP_MECHANICAL
from .units import (
    BAR_TO_PA,
    KMH_TO_M_S,
    MS_TO_S,
    PERCENT_TO_FRACTION,
    RPM_TO_RAD_S,
    K_to_degc,
    degc_to_K,
)

__all__ = ["SI_NAMES", "SiValue", "si_inputs", "to_dbc"]

#: An SI quantity: a float, a bool (``engine_running``) or None (mechanical coolant pump).
SiValue = float | bool | None


def _pump_to_si(duty_percent: float) -> float | None:
    if duty_percent == COOLANT_PUMP_MECHANICAL:
        return None
    return duty_percent * PERCENT_TO_FRACTION


def _pump_to_dbc(duty: float | None) -> float:
    if duty is None:
        return COOLANT_PUMP_MECHANICAL
    return float(duty) / PERCENT_TO_FRACTION


def _scale(factor: float) -> tuple[Callable[[float], float], Callable[[float], float]]:
    return (lambda v: v * factor), (lambda v: float(v) / factor)


_TEMP = (degc_to_K, K_to_degc)
_PERCENT = _scale(PERCENT_TO_FRACTION)

# DBC signal -> (SI name, DBC -> SI, SI -> DBC)
_CONVERSIONS: dict[str, tuple[str, Callable[[float], Any], Callable[[Any], float]]] = {
    "EngineSpeed": ("engine_speed_rad_s", *_scale(RPM_TO_RAD_S)),
    "BMEP": ("bmep_Pa", *_scale(BAR_TO_PA)),
    "EngineRunning": ("engine_running", lambda v: v >= 0.5, lambda v: 1.0 if v else 0.0),
    "VehicleSpeed": ("vehicle_speed_m_s", *_scale(KMH_TO_M_S)),
    "AmbientTemp": ("temp_ambient_K", *_TEMP),
    "CoolantTempEngineOut": ("temp_coolant_engine_out_K", *_TEMP),
    "CoolantPumpDuty": ("coolant_pump_duty", _pump_to_si, _pump_to_dbc),
    "FanDuty": ("fan_duty", *_PERCENT),
    "StagnantCoolantTemp": ("temp_stagnant_coolant_K", *_TEMP),
    "ValveBridgeTemp": ("temp_valve_bridge_K", *_TEMP),
    "CoolantTempEngineOutModel": ("temp_coolant_engine_out_model_K", *_TEMP),
    "OilTempModel": ("temp_oil_K", *_TEMP),
    "LoopLag": ("loop_lag_s", *_scale(MS_TO_S)),
}

#: DBC signal name -> SI name, for every physical contract signal.
SI_NAMES: dict[str, str] = {signal: entry[0] for signal, entry in _CONVERSIONS.items()}

_MESSAGE_OF = {s: m for m, signals in CONTRACT_SIGNALS.items() for s in signals}
_FROM_SI = {
    entry[0]: (_MESSAGE_OF[signal], signal, entry[2]) for signal, entry in _CONVERSIONS.items()
}


def si_inputs(values: Mapping[str, float]) -> dict[str, SiValue]:
    """SI quantities for the physical signals in ``values`` (DBC names, DBC units).

    Signals without an SI meaning (qualifiers, flags, unknown extras) are left out.
    ``coolant_pump_duty`` is None when the DBC value says the pump is mechanical.
    """
    result: dict[str, SiValue] = {}
    for signal, value in values.items():
        entry = _CONVERSIONS.get(signal)
        if entry is not None:
            result[entry[0]] = entry[1](value)
    return result


def to_dbc(si: Mapping[str, SiValue]) -> dict[str, dict[str, float]]:
    """DBC values grouped by message for the SI quantities in ``si``; KeyError for unknown names.

    ``{"engine_speed_rad_s": 100.0}`` -> ``{"EngineData": {"EngineSpeed": 954.9...}}``.
    """
    result: dict[str, dict[str, float]] = {}
    for name, value in si.items():
        try:
            message, signal, convert = _FROM_SI[name]
        except KeyError:
            raise KeyError(f"{name!r} is not an SI quantity of the DBC contract") from None
        result.setdefault(message, {})[signal] = convert(value)
    return result
