"""Fault bits, signal qualifiers and service modes published in ``VirtualTempStatus``.

Plain enums without dependencies, so that supervision can import them without pulling in
cantools. The DBC names the same values in CamelCase (``EngineDataE2E``, ``NotAvailable``);
:func:`enum_member_name` turns such a DBC name into the member name used here, and
:mod:`vtms_ecu.canio.dbc` checks on load that the DBC's value tables agree with these enums.
"""

from __future__ import annotations

import re
from enum import IntEnum, IntFlag

__all__ = [
    "E2E_FAULT",
    "TIMEOUT_FAULT",
    "FaultFlag",
    "Qualifier",
    "ServiceMode",
    "enum_member_name",
]


class FaultFlag(IntFlag):
    """Bits of the 24-bit ``FaultFlags`` signal; a set bit means the fault is active.

    Bits 16-20 are the physical consistency checks of :mod:`vtms_ecu.supervision.arbitration`;
    bits 21-23 are reserved (zero)."""

    ENGINE_DATA_TIMEOUT = 1 << 0
    ENGINE_DATA_E2E = 1 << 1
    VEHICLE_DATA_TIMEOUT = 1 << 2
    VEHICLE_DATA_E2E = 1 << 3
    COOLANT_DATA_TIMEOUT = 1 << 4
    COOLANT_DATA_E2E = 1 << 5
    ENGINE_SPEED_IMPLAUSIBLE = 1 << 6
    BMEP_IMPLAUSIBLE = 1 << 7
    VEHICLE_SPEED_IMPLAUSIBLE = 1 << 8
    AMBIENT_TEMP_IMPLAUSIBLE = 1 << 9
    COOLANT_SENSOR_FAULT = 1 << 10
    MODEL_DIVERGENCE = 1 << 11
    MODEL_STATE_INVALID = 1 << 12
    LOOP_OVERRUN = 1 << 13
    RESTORED_STATE_UNTRUSTED = 1 << 14
    INPUT_COMBINATION_IMPLAUSIBLE = 1 << 15
    COOLANT_SENSOR_IRRATIONAL = 1 << 16
    VALVE_BRIDGE_BELOW_COOLANT = 1 << 17
    METAL_BELOW_COOLANT = 1 << 18
    NODE_BELOW_AMBIENT = 1 << 19
    OUTPUT_BEYOND_PHYSICS = 1 << 20


class Qualifier(IntEnum):
    """Quality of one published virtual temperature (the ``*Qual`` signals, 2 bits)."""

    VALID = 0
    DEGRADED = 1
    SUBSTITUTE = 2
    NOT_AVAILABLE = 3


class ServiceMode(IntEnum):
    """Operating mode of the service (the ``ServiceMode`` signal, 2 bits)."""

    INIT = 0
    NORMAL = 1
    DEGRADED = 2
    FALLBACK = 3


#: The timeout fault bit of each input message.
TIMEOUT_FAULT: dict[str, FaultFlag] = {
    "EngineData": FaultFlag.ENGINE_DATA_TIMEOUT,
    "VehicleData": FaultFlag.VEHICLE_DATA_TIMEOUT,
    "CoolantData": FaultFlag.COOLANT_DATA_TIMEOUT,
}

#: The E2E (CRC, counter or length) fault bit of each input message.
E2E_FAULT: dict[str, FaultFlag] = {
    "EngineData": FaultFlag.ENGINE_DATA_E2E,
    "VehicleData": FaultFlag.VEHICLE_DATA_E2E,
    "CoolantData": FaultFlag.COOLANT_DATA_E2E,
}

_WORD_BOUNDARY = re.compile(r"(?<=[a-z])(?=[A-Z])")


def enum_member_name(dbc_name: str) -> str:
    """Map a DBC value name to its enum member name: ``EngineDataE2E`` -> ``ENGINE_DATA_E2E``."""
    return _WORD_BOUNDARY.sub("_", dbc_name).upper()
