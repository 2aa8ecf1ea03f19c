"""The input signals, their fault bits, limits and the thresholds of the supervision.

The physical limits narrow the DBC ranges to what the quantity can be on a road vehicle; the
rate limits say how fast it can move. Every threshold is a field of
:class:`SupervisionParams` with the reason for its default beside it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TypeGuard

from vtms_ecu.canio.faults import FaultFlag
from vtms_ecu.supervision.arbitration import ArbitrationParams
from vtms_ecu.supervision.checks import Debounce, RateLimit
from vtms_ecu.supervision.model_monitor import ModelMonitorParams

__all__ = [
    "AMBIENT_FAULTS",
    "COOLANT_DATA_FAULTS",
    "COOLANT_SENSOR_FAULTS",
    "ENGINE_FAULTS",
    "INPUT_GROUP",
    "INPUT_SIGNALS",
    "PHYSICAL_LIMITS",
    "RANGE_FAULT",
    "RATE_LIMITS",
    "VEHICLE_SPEED_FAULTS",
    "CombinationCheck",
    "InputSource",
    "SiValue",
    "SupervisionParams",
    "contract_sources",
    "is_number",
]

SiValue = float | bool | None

#: The SI input quantities of each input message (names as in ``vtms_ecu.canio.si``).
INPUT_SIGNALS: dict[str, tuple[str, ...]] = {
    "EngineData": ("engine_speed_rad_s", "bmep_Pa", "engine_running"),
    "VehicleData": ("vehicle_speed_m_s", "temp_ambient_K"),
    "CoolantData": ("temp_coolant_engine_out_K", "coolant_pump_duty", "fan_duty"),
}

#: The input group of each SI input. A group's TIMEOUT and E2E bits are set by the sources
#: (messages, polled PIDs) that carry one of its inputs: the three groups are the three input
#: messages of the contract, and a user's input map may spread a group over several sources.
INPUT_GROUP: dict[str, str] = {
    "engine_speed_rad_s": "EngineData",
    "bmep_Pa": "EngineData",
    "engine_running": "EngineData",
    "vehicle_speed_m_s": "VehicleData",
    "temp_ambient_K": "VehicleData",
    "temp_coolant_engine_out_K": "CoolantData",
    "coolant_pump_duty": "CoolantData",
    "fan_duty": "CoolantData",
}


@dataclass(frozen=True)
class InputSource:
    """One source of inputs (a message, a polled PID): the SI inputs it carries and its timeout,
    ``timeout_ns`` if given, else ``timeout_cycles`` times ``cycle_time_ns``."""

    inputs: tuple[str, ...]
    cycle_time_ns: int | None = None
    timeout_ns: int | None = None


def contract_sources(cycle_times_ns: Mapping[str, int]) -> dict[str, InputSource]:
    """The sources of the contract: its three input messages at their cycle times."""
    missing = sorted(set(INPUT_SIGNALS) - set(cycle_times_ns))
    if missing:
        raise ValueError(f"no cycle time for input messages {missing}")
    return {
        name: InputSource(inputs, cycle_time_ns=cycle_times_ns[name])
        for name, inputs in INPUT_SIGNALS.items()
    }


#: The fault bit a value outside its range or rate sets; signals without a bit only degrade.
RANGE_FAULT: dict[str, FaultFlag] = {
    "engine_speed_rad_s": FaultFlag.ENGINE_SPEED_IMPLAUSIBLE,
    "bmep_Pa": FaultFlag.BMEP_IMPLAUSIBLE,
    "vehicle_speed_m_s": FaultFlag.VEHICLE_SPEED_IMPLAUSIBLE,
    "temp_ambient_K": FaultFlag.AMBIENT_TEMP_IMPLAUSIBLE,
    "temp_coolant_engine_out_K": FaultFlag.COOLANT_SENSOR_FAULT,
}

#: Faults that leave the model without its heat input: FALLBACK with the engine substitute.
ENGINE_FAULTS = (
    FaultFlag.ENGINE_DATA_TIMEOUT
    | FaultFlag.ENGINE_DATA_E2E
    | FaultFlag.ENGINE_SPEED_IMPLAUSIBLE
    | FaultFlag.BMEP_IMPLAUSIBLE
    | FaultFlag.INPUT_COMBINATION_IMPLAUSIBLE
)
VEHICLE_DATA_FAULTS = FaultFlag.VEHICLE_DATA_TIMEOUT | FaultFlag.VEHICLE_DATA_E2E
VEHICLE_SPEED_FAULTS = VEHICLE_DATA_FAULTS | FaultFlag.VEHICLE_SPEED_IMPLAUSIBLE
AMBIENT_FAULTS = VEHICLE_DATA_FAULTS | FaultFlag.AMBIENT_TEMP_IMPLAUSIBLE
COOLANT_DATA_FAULTS = FaultFlag.COOLANT_DATA_TIMEOUT | FaultFlag.COOLANT_DATA_E2E
COOLANT_SENSOR_FAULTS = (
    COOLANT_DATA_FAULTS | FaultFlag.COOLANT_SENSOR_FAULT | FaultFlag.COOLANT_SENSOR_IRRATIONAL
)

_RPM = 2.0 * math.pi / 60.0

#: What each quantity can physically be (narrows the DBC range).
PHYSICAL_LIMITS: dict[str, tuple[float, float]] = {
    "engine_speed_rad_s": (0.0, 9000.0 * _RPM),  # no road engine turns backwards or above 9000
    "bmep_Pa": (-5.0e5, 35.0e5),  # motoring friction down to -5 bar; 35 bar: beyond any map
    "vehicle_speed_m_s": (0.0, 350.0 / 3.6),
    "temp_ambient_K": (233.15, 333.15),  # -40..60 degC, the automotive ambient range
    "temp_coolant_engine_out_K": (233.15, 423.15),  # -40..150 degC: above, the circuit boils
    "coolant_pump_duty": (0.0, 1.0),
    "fan_duty": (0.0, 1.0),
}

#: How fast each quantity can move (``hold_s``: how long a violation keeps the signal out).
RATE_LIMITS: dict[str, RateLimit] = {
    # Engine-out coolant moves at most ~2-3 K/s (a cold radiator charge when the thermostat
    # opens); 4 K/s + a 2 K allowance (1 K OBD-II resolution) still flags a 9 K jump.
    "temp_coolant_engine_out_K": RateLimit(4.0, 2.0, window_s=1.0, hold_s=10.0),
    # The ambient sensor sits behind the bumper with a thermal lag of tens of seconds.
    "temp_ambient_K": RateLimit(1.0, 2.0, window_s=2.0, hold_s=10.0),
    # Free revving of a small engine reaches ~10000 rpm/s; 15000 rpm/s plus 300 rpm.
    "engine_speed_rad_s": RateLimit(15000.0 * _RPM, 300.0 * _RPM, window_s=0.2, hold_s=1.0),
    # 1.5 g of braking or acceleration plus 1 m/s.
    "vehicle_speed_m_s": RateLimit(15.0, 1.0, window_s=1.0, hold_s=2.0),
}


@dataclass(frozen=True)
class SupervisionParams:
    """Thresholds of the supervision; the fallback operating point comes from the vehicle."""

    fallback_engine_speed_rad_s: float
    fallback_bmep_Pa: float
    timeout_cycles: float = 10.0
    e2e_fault_after: int = 5
    recovery_s: float = 2.0
    # After a FALLBACK the state carries the hot substitute: DEGRADED while the metal relaxes
    # (the valve bridge's time constant is a few seconds at load, ~20 s at idle).
    fallback_recovery_s: float = 20.0
    ambient_hold_s: float = 600.0
    conservative_ambient_K: float = 313.15  # 40 degC: a hot day, less cooling, errs hot
    loop_overrun_hold_s: float = 5.0
    model_invalid_hold_s: float = 10.0
    restored_untrusted_hold_s: float = 60.0
    # In FALLBACK the published valve bridge is the model's plus this margin (errs hot).
    fallback_valve_bridge_margin_K: float = 25.0
    physical_limits: dict[str, tuple[float, float]] = field(
        default_factory=lambda: dict(PHYSICAL_LIMITS)
    )
    rate_limits: dict[str, RateLimit] = field(default_factory=lambda: dict(RATE_LIMITS))
    # Combinations: a running engine below 100 rpm or a stopped one above 700 rpm (cranking
    # reaches ~300 rpm), or more than 2 bar BMEP while stopped, for longer than the debounce.
    combination_debounce_s: float = 1.0
    running_min_speed_rad_s: float = 100.0 * _RPM
    stopped_max_speed_rad_s: float = 700.0 * _RPM
    stopped_max_bmep_Pa: float = 2.0e5
    # An engine that has just stopped coasts to rest: above the stopped limit with
    # EngineRunning = 0 is plausible for this long while the speed falls and no load is reported
    # (a crankshaft runs down from idle or a hybrid's 1400 rpm stop in well under a second).
    spin_down_max_s: float = 1.0
    # Frozen coolant sensor: < 0.5 K of span over 120 s while the model, with coolant flowing,
    # moves by more than 10 K.
    frozen_window_s: float = 120.0
    frozen_sensor_span_K: float = 0.5
    frozen_model_span_K: float = 10.0
    model: ModelMonitorParams = field(default_factory=ModelMonitorParams)
    arbitration: ArbitrationParams = field(default_factory=ArbitrationParams)
    # Once a plausible coolant temperature is there, the start waits this long for the other
    # inputs (five cycles of the 100 ms messages) before it takes their substitutes.
    start_inputs_wait_s: float = 0.5


class CombinationCheck:
    """Engine signals that contradict each other, debounced both ways."""

    def __init__(self, p: SupervisionParams) -> None:
        ns = round(p.combination_debounce_s * 1e9)
        self._p = p
        self._debounce = Debounce(ns, ns)
        self._suspect = False
        self._prev_speed: float | None = None
        self._stopped_ns: int | None = None  # first frame of the current EngineRunning = 0 run

    @property
    def active(self) -> bool:
        """The contradiction held for the debounce time: the fault."""
        return self._debounce.active

    @property
    def suspect(self) -> bool:
        """The latest engine signals contradict each other (not yet debounced)."""
        return self._suspect

    def update(self, t_ns: int, speed: SiValue, bmep: SiValue, running: SiValue) -> bool:
        p = self._p
        if not (is_number(speed) and is_number(bmep)) or running is None:
            return self._debounce.active
        if running:
            bad = speed < p.running_min_speed_rad_s
            self._stopped_ns = None
        else:
            if self._stopped_ns is None:
                self._stopped_ns = t_ns
            coasting = (
                self._prev_speed is not None
                and speed < self._prev_speed
                and t_ns - self._stopped_ns <= round(p.spin_down_max_s * 1e9)
            )
            too_fast = speed > p.stopped_max_speed_rad_s and not coasting
            bad = too_fast or bmep > p.stopped_max_bmep_Pa
        self._prev_speed = speed
        self._suspect = bad
        return self._debounce.update(t_ns, bad)


def is_number(value: SiValue) -> TypeGuard[float]:
    return isinstance(value, int | float) and not isinstance(value, bool)
