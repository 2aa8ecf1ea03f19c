"""Input supervision, first version: timeouts, E2E debounce, range checks, modes, substitutes.

The service core calls :meth:`Supervisor.on_frame` once per received input frame and
:meth:`Supervisor.on_tick` once per real-time tick; each returns a verdict. Pure: time comes in
as ``t_ns`` arguments, nothing here reads a clock, logs or touches a bus.

Rules of this version (issue 4 extends them: observer, gradients, frozen signals, rationality):

* **timeout**: a message whose last usable frame is older than ``timeout_cycles`` times its
  ``GenMsgCycleTime`` (counted from the first tick while it never came) sets its TIMEOUT bit;
  the next usable frame clears it. :attr:`TickVerdict.timed_out` lists the messages that
  timed out at this tick, so that the caller resets their E2E counter state.
* **E2E**: a debounce counter per message goes up by one for each rejected frame (CRC,
  counter, length) and down by one for each accepted frame; the E2E bit is set when it reaches
  ``e2e_fault_after`` and cleared when it is back at zero.
* **range**: an accepted frame's signal outside its limits (the DBC's physical range) is not
  used and sets its IMPLAUSIBLE bit (``CoolantSensorFault`` for the coolant sensor) until an
  in-range value arrives.
* **substitutes** (all err hot): vehicle speed missing -> 0 (no ram air); ambient missing ->
  the last good value for ``ambient_hold_s``, then ``conservative_ambient_K``; cooling-circuit
  data missing -> no pump command, fan off; engine data missing -> the engine assumed running
  at the fallback operating point (full load), so that the valve bridge can only err hot.
* **mode**: INIT until every input message was usable once (or the start-up window, the
  longest timeout, has passed); then FALLBACK while engine data is missing or the model state
  was invalid, DEGRADED while any other input is missing or substituted or the loop overran,
  NORMAL otherwise. A worse mode applies at once; a better one only after it has held for
  ``recovery_s`` (hysteresis). Qualifiers follow the mode (INIT 3, NORMAL 0, DEGRADED 1,
  FALLBACK 2).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TypeGuard

from vtms_ecu.canio.faults import E2E_FAULT, TIMEOUT_FAULT, FaultFlag, Qualifier, ServiceMode

__all__ = [
    "ENGINE_FAULTS",
    "INPUT_SIGNALS",
    "RANGE_FAULT",
    "FrameVerdict",
    "Qualifiers",
    "SupervisionParams",
    "Supervisor",
    "TickVerdict",
]

SiValue = float | bool | None

#: The SI input quantities of each input message (names as in ``vtms_ecu.canio.si``).
INPUT_SIGNALS: dict[str, tuple[str, ...]] = {
    "EngineData": ("engine_speed_rad_s", "bmep_Pa", "engine_running"),
    "VehicleData": ("vehicle_speed_m_s", "temp_ambient_K"),
    "CoolantData": ("temp_coolant_engine_out_K", "coolant_pump_duty", "fan_duty"),
}

#: The fault bit a value outside its range sets; signals without a bit only degrade the mode.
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
)
_VEHICLE_DATA_FAULTS = FaultFlag.VEHICLE_DATA_TIMEOUT | FaultFlag.VEHICLE_DATA_E2E
_VEHICLE_SPEED_FAULTS = _VEHICLE_DATA_FAULTS | FaultFlag.VEHICLE_SPEED_IMPLAUSIBLE
_AMBIENT_FAULTS = _VEHICLE_DATA_FAULTS | FaultFlag.AMBIENT_TEMP_IMPLAUSIBLE
_COOLANT_DATA_FAULTS = FaultFlag.COOLANT_DATA_TIMEOUT | FaultFlag.COOLANT_DATA_E2E
_COOLANT_SENSOR_FAULTS = _COOLANT_DATA_FAULTS | FaultFlag.COOLANT_SENSOR_FAULT

_SEVERITY = {ServiceMode.NORMAL: 0, ServiceMode.DEGRADED: 1, ServiceMode.FALLBACK: 2}
_QUALIFIER_OF_MODE = {
    ServiceMode.INIT: Qualifier.NOT_AVAILABLE,
    ServiceMode.NORMAL: Qualifier.VALID,
    ServiceMode.DEGRADED: Qualifier.DEGRADED,
    ServiceMode.FALLBACK: Qualifier.SUBSTITUTE,
}
_NS = 1_000_000_000


@dataclass(frozen=True)
class SupervisionParams:
    """Thresholds of the supervision; the fallback operating point comes from the vehicle."""

    fallback_engine_speed_rad_s: float
    fallback_bmep_Pa: float
    timeout_cycles: float = 10.0
    e2e_fault_after: int = 5
    recovery_s: float = 2.0
    ambient_hold_s: float = 600.0
    conservative_ambient_K: float = 313.15  # 40 degC: a hot day, less cooling, errs hot
    loop_overrun_hold_s: float = 5.0
    model_invalid_hold_s: float = 10.0


@dataclass(frozen=True, slots=True)
class Qualifiers:
    """Qualifier of each published virtual temperature."""

    stagnant_coolant: Qualifier
    valve_bridge: Qualifier
    coolant_engine_out_model: Qualifier

    @classmethod
    def all(cls, q: Qualifier) -> Qualifiers:
        return cls(q, q, q)


@dataclass(frozen=True, slots=True)
class FrameVerdict:
    """What the supervision made of one frame: used at all, and which signals it refused."""

    message: str
    accepted: bool
    rejected_signals: tuple[str, ...] = ()


@dataclass(frozen=True, slots=True)
class TickVerdict:
    """The state of the inputs at one tick and what the model should run on.

    ``inputs`` holds the model's boundary signals by SI name (the fields of
    ``vtms_ecu.model.network.Inputs``), substitutes included. ``initial_temp_K`` is the
    temperature a cold start would give every node: the measured coolant, else the ambient.
    ``start_model`` is True at the tick where INIT ends.
    """

    t_ns: int
    mode: ServiceMode
    faults: FaultFlag
    qualifiers: Qualifiers
    inputs: Mapping[str, SiValue]
    substituted: tuple[str, ...]
    initial_temp_K: float
    start_model: bool = False
    timed_out: tuple[str, ...] = ()


@dataclass
class _Message:
    timeout_ns: int
    last_good_ns: int | None = None
    debounce: int = 0
    e2e_fault: bool = False
    timed_out: bool = False


@dataclass
class _Signal:
    lo: float
    hi: float
    value: SiValue = None
    good_ns: int | None = None
    implausible: bool = False


@dataclass
class _Hold:
    """A fault that stays active for a hold time after its last occurrence."""

    hold_ns: int
    last_ns: int | None = None

    def active(self, t_ns: int) -> bool:
        return self.last_ns is not None and t_ns - self.last_ns < self.hold_ns


@dataclass
class _ModeFilter:
    """Worse at once, better only after ``recovery_ns`` of holding the better target."""

    recovery_ns: int
    mode: ServiceMode = ServiceMode.INIT
    better_since_ns: int | None = None

    def update(self, target: ServiceMode, t_ns: int) -> ServiceMode:
        if self.mode is ServiceMode.INIT or _SEVERITY[target] >= _SEVERITY[self.mode]:
            self.mode, self.better_since_ns = target, None
        elif self.better_since_ns is None:
            self.better_since_ns = t_ns
        elif t_ns - self.better_since_ns >= self.recovery_ns:
            self.mode, self.better_since_ns = target, None
        return self.mode


@dataclass
class Supervisor:
    """Bookkeeping of the inputs; call :meth:`on_frame` per frame and :meth:`on_tick` per tick.

    ``cycle_times_ns`` gives each input message's cycle time, ``limits`` each SI input's
    (min, max) range; signals without limits (``engine_running``) are not range-checked.
    """

    cycle_times_ns: Mapping[str, int]
    limits: Mapping[str, tuple[float, float]]
    params: SupervisionParams
    _messages: dict[str, _Message] = field(init=False)
    _signals: dict[str, _Signal] = field(init=False)
    _start_ns: int | None = field(init=False, default=None)
    _initialised: bool = field(init=False, default=False)
    _overrun: _Hold = field(init=False)
    _model_invalid: _Hold = field(init=False)
    _mode: _ModeFilter = field(init=False)

    def __post_init__(self) -> None:
        p = self.params
        missing = sorted(set(INPUT_SIGNALS) - set(self.cycle_times_ns))
        if missing:
            raise ValueError(f"no cycle time for input messages {missing}")
        self._messages = {
            name: _Message(round(p.timeout_cycles * self.cycle_times_ns[name]))
            for name in INPUT_SIGNALS
        }
        unbounded = (-float("inf"), float("inf"))
        self._signals = {
            name: _Signal(*self.limits.get(name, unbounded))
            for names in INPUT_SIGNALS.values()
            for name in names
        }
        self._overrun = _Hold(round(p.loop_overrun_hold_s * _NS))
        self._model_invalid = _Hold(round(p.model_invalid_hold_s * _NS))
        self._mode = _ModeFilter(round(p.recovery_s * _NS))

    @property
    def startup_window_ns(self) -> int:
        """How long INIT waits for every input before starting with substitutes."""
        return max(m.timeout_ns for m in self._messages.values())

    def on_frame(
        self, message: str, t_ns: int, usable: bool, values: Mapping[str, SiValue]
    ) -> FrameVerdict:
        """Account for one input frame; ``usable`` is the E2E verdict, ``values`` in SI."""
        m = self._messages.get(message)
        if m is None:
            return FrameVerdict(message, False)
        if not usable:
            m.debounce = min(m.debounce + 1, self.params.e2e_fault_after)
            if m.debounce >= self.params.e2e_fault_after:
                m.e2e_fault = True
            return FrameVerdict(message, False)
        m.debounce = max(m.debounce - 1, 0)
        if m.debounce == 0:
            m.e2e_fault = False
        m.last_good_ns = t_ns
        m.timed_out = False
        rejected: list[str] = []
        for name in INPUT_SIGNALS[message]:
            if name not in values:
                continue
            s = self._signals[name]
            value = values[name]
            if _is_number(value) and not s.lo <= value <= s.hi:  # NaN is out of range too
                s.implausible = True
                rejected.append(name)
                continue
            s.implausible = False
            s.value = value
            s.good_ns = t_ns
        return FrameVerdict(message, True, tuple(rejected))

    def report_model_invalid(self, t_ns: int) -> None:
        """The model state was not finite (or out of bounds) and has been re-initialised."""
        self._model_invalid.last_ns = t_ns

    def on_tick(self, t_ns: int, deadline_missed: bool = False) -> TickVerdict:
        """The faults, mode, qualifiers and model inputs at ``t_ns``."""
        if self._start_ns is None:
            self._start_ns = t_ns
        if deadline_missed:
            self._overrun.last_ns = t_ns
        faults = FaultFlag(0)
        timed_out: list[str] = []
        for name, m in self._messages.items():
            since = m.last_good_ns if m.last_good_ns is not None else self._start_ns
            if t_ns - since > m.timeout_ns:
                if not m.timed_out:
                    timed_out.append(name)
                m.timed_out = True
            if m.timed_out:
                faults |= TIMEOUT_FAULT[name]
            if m.e2e_fault:
                faults |= E2E_FAULT[name]
        for name, s in self._signals.items():
            if s.implausible and name in RANGE_FAULT:
                faults |= RANGE_FAULT[name]
        if self._overrun.active(t_ns):
            faults |= FaultFlag.LOOP_OVERRUN
        if self._model_invalid.active(t_ns):
            faults |= FaultFlag.MODEL_STATE_INVALID

        inputs, substituted = self._inputs(t_ns, faults)
        start_model = False
        if not self._initialised:
            all_seen = all(m.last_good_ns is not None for m in self._messages.values())
            window_over = t_ns - self._start_ns >= self.startup_window_ns
            if (all_seen and not faults) or window_over:
                self._initialised = start_model = True
        if not self._initialised:
            target = ServiceMode.INIT
        elif faults & (ENGINE_FAULTS | FaultFlag.MODEL_STATE_INVALID):
            target = ServiceMode.FALLBACK
        elif faults or substituted:
            target = ServiceMode.DEGRADED
        else:
            target = ServiceMode.NORMAL
        mode = self._mode.update(target, t_ns)
        return TickVerdict(
            t_ns=t_ns,
            mode=mode,
            faults=faults,
            qualifiers=Qualifiers.all(_QUALIFIER_OF_MODE[mode]),
            inputs=inputs,
            substituted=substituted,
            initial_temp_K=self._initial_temp_K(t_ns, faults),
            start_model=start_model,
            timed_out=tuple(timed_out),
        )

    def _usable(self, name: str, faults: FaultFlag, blocking: FaultFlag) -> bool:
        s = self._signals[name]
        return s.good_ns is not None and not s.implausible and not faults & blocking

    def _inputs(self, t_ns: int, faults: FaultFlag) -> tuple[dict[str, SiValue], tuple[str, ...]]:
        p = self.params
        sig = self._signals
        substituted: list[str] = []
        inputs: dict[str, SiValue] = {}
        if self._usable("engine_speed_rad_s", faults, ENGINE_FAULTS) and self._usable(
            "bmep_Pa", faults, ENGINE_FAULTS
        ):
            inputs["engine_speed_rad_s"] = sig["engine_speed_rad_s"].value
            inputs["bmep_Pa"] = sig["bmep_Pa"].value
            running = sig["engine_running"].value
            inputs["engine_running"] = bool(running) if running is not None else True
        else:
            inputs["engine_speed_rad_s"] = p.fallback_engine_speed_rad_s
            inputs["bmep_Pa"] = p.fallback_bmep_Pa
            inputs["engine_running"] = True
            substituted += ["engine_speed_rad_s", "bmep_Pa", "engine_running"]
        if self._usable("vehicle_speed_m_s", faults, _VEHICLE_SPEED_FAULTS):
            inputs["vehicle_speed_m_s"] = sig["vehicle_speed_m_s"].value
        else:
            inputs["vehicle_speed_m_s"] = 0.0
            substituted.append("vehicle_speed_m_s")
        ambient = sig["temp_ambient_K"]
        if self._usable("temp_ambient_K", faults, _AMBIENT_FAULTS):
            inputs["temp_ambient_K"] = ambient.value
        else:
            inputs["temp_ambient_K"] = self._held_ambient_K(t_ns)
            substituted.append("temp_ambient_K")
        for name, substitute in (("coolant_pump_duty", None), ("fan_duty", 0.0)):
            s = sig[name]
            if s.good_ns is not None and not s.implausible and not faults & _COOLANT_DATA_FAULTS:
                inputs[name] = s.value
            else:
                inputs[name] = substitute
                substituted.append(name)
        return inputs, tuple(substituted)

    def _held_ambient_K(self, t_ns: int) -> float:
        s = self._signals["temp_ambient_K"]
        hold_ns = round(self.params.ambient_hold_s * _NS)
        if s.good_ns is not None and _is_number(s.value) and t_ns - s.good_ns <= hold_ns:
            return float(s.value)
        return self.params.conservative_ambient_K

    def _initial_temp_K(self, t_ns: int, faults: FaultFlag) -> float:
        coolant = self._signals["temp_coolant_engine_out_K"]
        if self._usable("temp_coolant_engine_out_K", faults, _COOLANT_SENSOR_FAULTS) and _is_number(
            coolant.value
        ):
            return float(coolant.value)
        return self._held_ambient_K(t_ns)


def _is_number(value: SiValue) -> TypeGuard[float]:
    return isinstance(value, int | float) and not isinstance(value, bool)
