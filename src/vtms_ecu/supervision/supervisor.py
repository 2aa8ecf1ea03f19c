"""Input and model supervision: timeouts, E2E, range, rate, frozen, combinations, modes.

The service core calls :meth:`Supervisor.on_frame` once per received input frame,
:meth:`Supervisor.on_tick` at the start of each real-time tick (model inputs, substitutes, the
measurement the observer may use) and :meth:`Supervisor.on_model` after the model step (the
final faults, mode and qualifiers to publish, and whether to re-initialise the state). Pure:
time comes in as ``t_ns``; nothing here reads a clock, logs or touches a bus.

Rules (the fallback table in the README lists them with their detection times):

* **sources**: the inputs come from sources (:class:`~vtms_ecu.supervision.inputs.InputSource`:
  the contract's three input messages, or what a user's input map names: messages, polled
  PIDs). Each input belongs to a group (:data:`~vtms_ecu.supervision.inputs.INPUT_GROUP`:
  EngineData, VehicleData, CoolantData); a source's timeout and E2E faults set the bits of the
  groups of its inputs, and make only its own inputs unusable.
* **timeout**: a source whose last usable frame is older than its timeout (``timeout_cycles``
  times its cycle time unless the source gives one; counted from the first tick while it never
  came) sets its TIMEOUT bit; the next usable frame clears it. :attr:`TickVerdict.timed_out`
  lists the sources that timed out at this tick, so that the caller resets their counters.
* **E2E**: a debounce counter per source goes up by one per rejected frame (CRC, counter,
  length, checksum, MAC) and down by one per accepted frame; the E2E bit is set at
  ``e2e_fault_after`` and cleared back at zero. A rejected frame's values are never used.
* **range**: a value outside the DBC range or its physical limits is not used and sets the
  signal's IMPLAUSIBLE bit (``CoolantSensorFault`` for the sensor) until an in-range value comes.
* **rate**: a value that moved faster than its :class:`~vtms_ecu.supervision.checks.RateLimit`
  (a coolant temperature does not jump 9 K in a second) is not used; the same bit holds for
  the limit's ``hold_s`` after the last violation.
* **frozen**: the coolant sensor constant while the model's engine-out coolant, with coolant
  flowing, moved a lot (``CoolantSensorFault``).
* **combination**: engine speed clearly above cranking with ``EngineRunning`` = 0, running with
  the crankshaft standing, or load without the engine running: at once the engine is taken as
  running (errs hot, DEGRADED); held for ``combination_debounce_s`` it is
  ``InputCombinationImplausible`` and the engine data are not used.
* **substitutes** (all err hot): engine data unusable -> the engine running at the fallback
  operating point (full load); vehicle speed -> 0 (no ram air); ambient -> the last good value
  for ``ambient_hold_s``, then ``conservative_ambient_K``; pump and fan -> not commanded / off.
* **model** (:mod:`~vtms_ecu.supervision.model_monitor`): an invalid state or energy balance
  and the rationality of the engine-out coolant against the sensor; both re-initialise.
* **start**: INIT until the model can start from something measured: a plausible coolant
  temperature (never an assumed one) in two consecutive usable frames (a frozen sender repeats
  one), then at once if every other input was usable once and nothing is wrong, else
  ``start_inputs_wait_s`` later with substitutes. With a stored state to
  start from (:attr:`Supervisor.unmeasured_start`) the start does not wait for the coolant
  sensor longer than the start-up window (the longest timeout): an unchecked start, on
  substitutes for whatever else is missing.
  :meth:`Supervisor.start_waiting_for` says what the start waits for.
* **mode**: INIT until the start; FALLBACK while engine data are unusable or the model state
  was invalid; DEGRADED while anything else is faulty or substituted, and for
  ``fallback_recovery_s`` after a FALLBACK; NORMAL otherwise. A worse mode applies at once;
  the published mode is the worst target of the last ``recovery_s`` (hysteresis). Qualifiers
  follow the mode (INIT 3, NORMAL 0, DEGRADED 1, FALLBACK 2); while the sensor is not
  plausible ``CoolantTempEngineOutModel`` is its substitute (qualifier 2).
* **arbitration** (:mod:`~vtms_ecu.supervision.arbitration`): a coolant sensor that leaves
  the model after a jump, reads colder than the energy balance allows or below ambient while
  fuel burns is suspect (``CoolantSensorIrrational``): not used, the engine-out output is the
  model's substitute, until it agrees with the model again; a divergence re-initialises from
  the sensor only when the sensor is consistent with the physics. The state checks and the
  3-sigma bound rule add their own bits every tick (DEGRADED; an output beyond its bound is
  never Valid).
* **uncertainty and convergence** (:mod:`~vtms_ecu.supervision.sigma`, with a ``sigma_rule``):
  an output whose latest sigma (:attr:`ModelCheck.sigma_K`) is above its limit, or that has
  none yet, is at least Degraded; it has converged (:attr:`Supervisor.converged`) once its
  sigma is within its limit.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

from vtms_ecu.canio.faults import E2E_FAULT, TIMEOUT_FAULT, FaultFlag, Qualifier, ServiceMode
from vtms_ecu.supervision.arbitration import SensorArbiter, StateChecks, beyond_bounds
from vtms_ecu.supervision.checks import FrozenCheck, Hold, RateCheck
from vtms_ecu.supervision.diagnostics import FaultStatistics
from vtms_ecu.supervision.inputs import (
    AMBIENT_FAULTS,
    COOLANT_DATA_FAULTS,
    COOLANT_SENSOR_FAULTS,
    ENGINE_FAULTS,
    INPUT_GROUP,
    INPUT_SIGNALS,
    RANGE_FAULT,
    VEHICLE_SPEED_FAULTS,
    CombinationCheck,
    InputSource,
    SiValue,
    SupervisionParams,
    contract_sources,
    is_number,
)
from vtms_ecu.supervision.model_monitor import ModelCheck, ModelMonitor
from vtms_ecu.supervision.sigma import OutputConvergence, OutputSigmas, SigmaRule
from vtms_ecu.supervision.verdicts import (
    QUALIFIER_OF_MODE,
    FrameVerdict,
    ModeFilter,
    Qualifiers,
    TickVerdict,
)

__all__ = [
    "ENGINE_FAULTS",
    "INPUT_SIGNALS",
    "RANGE_FAULT",
    "FrameVerdict",
    "ModelCheck",
    "Qualifiers",
    "SupervisionParams",
    "Supervisor",
    "TickVerdict",
]

_FALLBACK_FAULTS = ENGINE_FAULTS | FaultFlag.MODEL_STATE_INVALID
#: Faults that are no reason to wait for better inputs before starting the model.
_NOT_BLOCKING_INIT = (
    FaultFlag.RESTORED_STATE_UNTRUSTED
    | FaultFlag.LOOP_OVERRUN
    | FaultFlag.MODEL_STATE_INVALID
    | FaultFlag.MODEL_DIVERGENCE
)
_NS = 1_000_000_000
_RANGE_BIT = {name: bit.value for name, bit in RANGE_FAULT.items()}
_SOURCE_BITS = (TIMEOUT_FAULT["EngineData"] | E2E_FAULT["EngineData"]).value | (
    TIMEOUT_FAULT["VehicleData"] | E2E_FAULT["VehicleData"] | COOLANT_DATA_FAULTS
).value
# What else, besides its own source's timeout and E2E faults, keeps an input out.
_ENGINE = ENGINE_FAULTS.value & ~_SOURCE_BITS
_VEHICLE_SPEED = VEHICLE_SPEED_FAULTS.value & ~_SOURCE_BITS
_AMBIENT = AMBIENT_FAULTS.value & ~_SOURCE_BITS
_COOLANT_DATA = COOLANT_DATA_FAULTS.value & ~_SOURCE_BITS
_COOLANT_SENSOR = COOLANT_SENSOR_FAULTS.value & ~_SOURCE_BITS
_ENGINE_INPUTS = frozenset(("engine_speed_rad_s", "bmep_Pa", "engine_running"))
_BMEP_FUEL_CUT_Pa = -0.5e5  # below this BMEP the engine is motored (overrun fuel cut)


def _fuel_burning(inputs: Mapping[str, SiValue]) -> bool:
    """The engine runs and is not motored: fuel burns (the model's inputs, substitutes too)."""
    bmep = inputs.get("bmep_Pa")
    return (
        inputs.get("engine_running") is True
        and is_number(bmep)
        and float(bmep) >= _BMEP_FUEL_CUT_Pa
    )


def _fields(q: Qualifiers) -> tuple[Qualifier, Qualifier, Qualifier, Qualifier]:
    return (q.stagnant_coolant, q.valve_bridge, q.coolant_engine_out_model, q.oil)


@dataclass
class _Message:
    timeout_ns: int
    timeout_bits: int = 0  # the TIMEOUT bits of the groups of its inputs
    e2e_bits: int = 0
    engine: bool = False  # carries an engine input: the combination check runs on its frames
    last_good_ns: int | None = None
    debounce: int = 0
    e2e_fault: bool = False
    timed_out: bool = False
    run: int = 0  # consecutive usable frames, counted up to 2 (the first one is unconfirmed)


@dataclass
class _Signal:
    lo: float
    hi: float
    rate: RateCheck | None = None
    rate_hold: Hold | None = None
    value: SiValue = None
    good_ns: int | None = None
    implausible: bool = False
    seen: SiValue = None  # the latest value received, used or not

    def faulty(self, t_ns: int) -> bool:
        return self.implausible or (self.rate_hold is not None and self.rate_hold.active(t_ns))


@dataclass
class Supervisor:
    """Bookkeeping of inputs and model; call on_frame per frame, on_tick + on_model per tick.

    ``cycle_times_ns`` gives each input message's cycle time, ``limits`` each SI input's
    (min, max) range from the DBC; the params' physical limits narrow them. Signals without
    limits (``engine_running``) are not range-checked. ``sources`` (default: the contract's
    three messages at ``cycle_times_ns``) says where each input comes from; ``constants``
    holds the inputs an input map fixes (a mechanical pump, no fan signal, a fixed ambient:
    the last one counts as a substitute). ``sigma_rule`` None: the qualifiers follow the mode
    and the faults alone (no model reports a sigma).
    """

    cycle_times_ns: Mapping[str, int]
    limits: Mapping[str, tuple[float, float]]
    params: SupervisionParams
    sources: Mapping[str, InputSource] | None = None
    constants: Mapping[str, SiValue] = field(default_factory=dict)
    sigma_rule: SigmaRule | None = None
    statistics: FaultStatistics = field(init=False, default_factory=FaultStatistics)
    _messages: dict[str, _Message] = field(init=False)
    _inputs_of: dict[str, tuple[str, ...]] = field(init=False)
    _source_of: dict[str, _Message] = field(init=False)
    _signals: dict[str, _Signal] = field(init=False)
    _start_ns: int | None = field(init=False, default=None)
    _initialised: bool = field(init=False, default=False)
    _overrun: Hold = field(init=False)
    _model_invalid: Hold = field(init=False)
    _restored: Hold = field(init=False)
    _mode: ModeFilter = field(init=False)
    _frozen: FrozenCheck = field(init=False)
    _combination: CombinationCheck = field(init=False)
    _monitor: ModelMonitor = field(init=False)
    _divergence: bool = field(init=False, default=False)
    _raw_measured_K: float | None = field(init=False, default=None)
    _restored_pending: bool = field(init=False, default=False)
    _prev_out_K: float | None = field(init=False, default=None)
    _model_path_K: float = field(init=False, default=0.0)
    _last: TickVerdict | None = field(init=False, default=None)
    _sigma: OutputSigmas | None = field(init=False, default=None)
    _first_coolant_ns: int | None = field(init=False, default=None)
    _arbiter: SensorArbiter = field(init=False)
    _state_checks: StateChecks = field(init=False)
    _fuel_s: float = field(init=False, default=0.0)  # fuel burnt since the engine started [s]
    _burn_s: float = field(init=False, default=0.0)  # fuel burnt without a break until now [s]
    _fuel_prev_ns: int | None = field(init=False, default=None)
    #: A stored state exists to start from without a coolant measurement (set by the service).
    unmeasured_start: bool = field(init=False, default=False)

    def __post_init__(self) -> None:
        p = self.params
        sources = self.sources
        if sources is None:
            sources = contract_sources(self.cycle_times_ns)
        self._messages, self._inputs_of, self._source_of = {}, {}, {}
        for name, source in sources.items():
            unknown = sorted(set(source.inputs) - set(INPUT_GROUP))
            if unknown:
                raise ValueError(f"source {name}: unknown inputs {unknown}")
            if source.timeout_ns is not None:
                timeout_ns = source.timeout_ns
            elif source.cycle_time_ns is not None:
                timeout_ns = round(p.timeout_cycles * source.cycle_time_ns)
            else:
                raise ValueError(f"source {name}: neither a cycle time nor a timeout")
            groups = {INPUT_GROUP[i] for i in source.inputs}
            m = _Message(
                timeout_ns,
                timeout_bits=sum(TIMEOUT_FAULT[g].value for g in groups),
                e2e_bits=sum(E2E_FAULT[g].value for g in groups),
                engine=bool(_ENGINE_INPUTS & set(source.inputs)),
            )
            self._messages[name] = m
            self._inputs_of[name] = tuple(source.inputs)
            for i in source.inputs:
                if i in self._source_of:
                    raise ValueError(f"input {i} has two sources")
                self._source_of[i] = m
        self._signals = {}
        for names in INPUT_SIGNALS.values():
            for name in names:
                lo, hi = self.limits.get(name, (-float("inf"), float("inf")))
                plo, phi = p.physical_limits.get(name, (lo, hi))
                s = _Signal(max(lo, plo), min(hi, phi))
                limit = p.rate_limits.get(name)
                if limit is not None:
                    s.rate = RateCheck(limit)
                    s.rate_hold = Hold(round(limit.hold_s * _NS))
                self._signals[name] = s
        self._overrun = Hold(round(p.loop_overrun_hold_s * _NS))
        self._model_invalid = Hold(round(p.model_invalid_hold_s * _NS))
        self._restored = Hold(round(p.restored_untrusted_hold_s * _NS))
        self._mode = ModeFilter(round(p.recovery_s * _NS), round(p.fallback_recovery_s * _NS))
        self._frozen = FrozenCheck(
            p.frozen_window_s, 1.0, p.frozen_sensor_span_K, p.frozen_model_span_K
        )
        self._combination = CombinationCheck(p)
        self._monitor = ModelMonitor(p.model)
        self._arbiter = SensorArbiter(p.arbitration)
        self._state_checks = StateChecks(p.arbitration)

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
            m.run = 0
            m.debounce = min(m.debounce + 1, self.params.e2e_fault_after)
            if m.debounce >= self.params.e2e_fault_after:
                m.e2e_fault = True
            return FrameVerdict(message, False)
        m.run = min(m.run + 1, 2)
        m.debounce = max(m.debounce - 1, 0)
        if m.debounce == 0:
            m.e2e_fault = False
        m.last_good_ns = t_ns
        m.timed_out = False
        rejected: list[str] = []
        for name in self._inputs_of[message]:
            if name not in values:
                continue
            s = self._signals[name]
            value = values[name]
            s.seen = value
            if is_number(value) and not s.lo <= value <= s.hi:  # NaN is out of range too
                s.implausible = True
                rejected.append(name)
                continue
            s.implausible = False
            if s.rate is not None and is_number(value) and s.rate.update(t_ns, float(value)):
                assert s.rate_hold is not None
                s.rate_hold.trigger(t_ns)
            if s.rate_hold is not None and s.rate_hold.active(t_ns):
                rejected.append(name)
                continue
            s.value = value
            s.good_ns = t_ns
        if m.engine:
            sig = self._signals
            self._combination.update(
                t_ns,
                sig["engine_speed_rad_s"].value,
                sig["bmep_Pa"].value,
                sig["engine_running"].value,
            )
        return FrameVerdict(message, True, tuple(rejected))

    def report_model_invalid(self, t_ns: int) -> None:
        """The model state was not usable and has been re-initialised (also via on_model)."""
        self._model_invalid.trigger(t_ns)

    def report_restored(self, t_ns: int | None, trusted: bool) -> None:
        """The persistence restored a state (``trusted``) or rejected/distrusts it.

        An untrusted state (stale, wrong vehicle, failed checks) means the service started from
        the sensor instead: ``RestoredStateUntrusted`` and DEGRADED for
        ``restored_untrusted_hold_s`` while the metal temperatures settle. ``t_ns`` None (before
        the first tick): the hold starts at the first tick.
        """
        if trusted:
            self._restored.clear()
            self._restored_pending = False
        elif t_ns is None and self._start_ns is None:
            self._restored_pending = True
        else:
            self._restored.trigger(t_ns if t_ns is not None else self._latest_ns())

    def on_tick(self, t_ns: int, deadline_missed: bool = False) -> TickVerdict:
        """The input faults, mode, qualifiers and model inputs at ``t_ns``."""
        if self._start_ns is None:
            self._start_ns = t_ns
        if self._restored_pending:
            self._restored_pending = False
            self._restored.trigger(t_ns)
        if self._last is not None:
            self.statistics.record(self._last.t_ns, self._last.faults, self._last.mode)
        if deadline_missed:
            self._overrun.trigger(t_ns)
        faults = 0  # an int while it is built: IntFlag operators are slow on this path
        timed_out: list[str] = []
        for name, m in self._messages.items():
            since = m.last_good_ns if m.last_good_ns is not None else self._start_ns
            if t_ns - since > m.timeout_ns:
                if not m.timed_out:
                    timed_out.append(name)
                m.timed_out = True
            if m.timed_out:
                faults |= m.timeout_bits
            if m.e2e_fault:
                faults |= m.e2e_bits
        for name, bit in _RANGE_BIT.items():
            if self._signals[name].faulty(t_ns):
                faults |= bit
        # The frozen check sees the sensor as long as nothing else is wrong with it, so that
        # it can also tell when the sensor moves again.
        self._raw_measured_K = self._measurement_K(t_ns, faults)
        if self._frozen.frozen(t_ns):
            faults |= FaultFlag.COOLANT_SENSOR_FAULT.value
        if self._combination.active:
            faults |= FaultFlag.INPUT_COMBINATION_IMPLAUSIBLE.value
        if self._overrun.active(t_ns):
            faults |= FaultFlag.LOOP_OVERRUN.value
        if self._model_invalid.active(t_ns):
            faults |= FaultFlag.MODEL_STATE_INVALID.value
        if self._restored.active(t_ns):
            faults |= FaultFlag.RESTORED_STATE_UNTRUSTED.value
        if self._divergence:
            faults |= FaultFlag.MODEL_DIVERGENCE.value
        if self._arbiter.suspect:
            faults |= FaultFlag.COOLANT_SENSOR_IRRATIONAL.value

        inputs, substituted = self._inputs(t_ns, faults)
        self._count_fuel(t_ns, inputs)
        measured = self._measurement_K(t_ns, faults)
        if self._initialised and self._arbiter.jump_pending:
            measured = None  # the arbitration judges the level after a jump first
        start_model = False
        if not self._initialised and self._start_due(t_ns, faults, measured):
            self._initialised = start_model = True
        flags = FaultFlag(faults)
        mode, qualifiers, margin = self._publish(t_ns, flags, bool(substituted))
        verdict = TickVerdict(
            t_ns=t_ns,
            mode=mode,
            faults=flags,
            qualifiers=qualifiers,
            inputs=inputs,
            substituted=substituted,
            initial_temp_K=measured if measured is not None else self._held_ambient_K(t_ns),
            start_model=start_model,
            timed_out=tuple(timed_out),
            measurement_K=measured,
            valve_bridge_margin_K=margin,
        )
        self._last = verdict
        return verdict

    def _start_due(self, t_ns: int, faults: int, measured: float | None) -> bool:
        """The start rule (module doc): a plausible coolant, then the other inputs."""
        coolant = self._source_of.get("temp_coolant_engine_out_K")
        if measured is not None and coolant is not None and coolant.run < 2:
            measured = None  # one frame is no evidence yet: a frozen sender repeats it
        if measured is None:
            self._first_coolant_ns = None
            if not self.unmeasured_start:
                return False
            assert self._start_ns is not None
            return t_ns - self._start_ns >= self.startup_window_ns
        if self._first_coolant_ns is None:
            self._first_coolant_ns = t_ns
        all_seen = all(m.last_good_ns is not None for m in self._messages.values())
        if all_seen and not faults & ~_NOT_BLOCKING_INIT.value:
            return True
        return t_ns - self._first_coolant_ns >= round(self.params.start_inputs_wait_s * _NS)

    def start_waiting_for(self, t_ns: int) -> str:
        """What the start waits for, in a few words ("" once started): for the start log line."""
        if self._initialised:
            return ""
        m = self._source_of.get("temp_coolant_engine_out_K")
        if m is None:
            return "a plausible coolant temperature (no source of it in the input map)"
        source = next(name for name, msg in self._messages.items() if msg is m)
        s = self._signals["temp_coolant_engine_out_K"]
        if m.last_good_ns is None or m.run < 2:
            if m.last_good_ns is not None:
                why = "not confirmed by a second frame"
            else:
                why = "frames rejected by E2E" if m.debounce else "no frame yet"
            return f"a plausible coolant temperature ({source}: {why})"
        if s.implausible:
            seen = f"{s.seen:.2f} K" if is_number(s.seen) else repr(s.seen)
            return (
                f"a plausible coolant temperature (read {seen}, outside {s.lo:.2f}..{s.hi:.2f} K)"
            )
        if s.faulty(t_ns):
            return "a plausible coolant temperature (it jumped faster than a coolant can)"
        if t_ns - m.last_good_ns > m.timeout_ns:
            return f"a plausible coolant temperature ({source} stopped)"
        missing = [name for name, msg in self._messages.items() if msg.last_good_ns is None]
        wait = self.params.start_inputs_wait_s
        if missing:
            return f"{', '.join(missing)} (at most {wait:g} s after the coolant)"
        return f"inputs without faults (at most {wait:g} s after the coolant)"

    @property
    def converged(self) -> OutputConvergence:
        """Per output: its latest sigma is within its limit (no rule: every one)."""
        if self.sigma_rule is None:
            return OutputConvergence(True, True, True, True)
        return self.sigma_rule.within(self._sigma)

    def on_start(self, t_ns: int) -> TickVerdict:
        """The verdict of the tick where the model started, again with what the start itself
        reported (``report_restored``), so that the first published status already says it."""
        tick = self._last
        if tick is None or tick.t_ns != t_ns:
            return self.on_tick(t_ns)
        faults = tick.faults
        if self._restored.active(t_ns):
            faults |= FaultFlag.RESTORED_STATE_UNTRUSTED
        mode, qualifiers, margin = self._publish(t_ns, faults, bool(tick.substituted))
        self._last = replace(
            tick, mode=mode, faults=faults, qualifiers=qualifiers, valve_bridge_margin_K=margin
        )
        return self._last

    def on_model(self, t_ns: int, check: ModelCheck) -> TickVerdict:
        """After the model step of this tick: model faults, re-initialisation, final verdict."""
        tick = self._last
        if tick is None or tick.t_ns != t_ns:
            tick = self.on_tick(t_ns)
        raw = self._raw_measured_K
        flowing = check.coolant_flowing and tick.mode is not ServiceMode.INIT
        # The model's own movement: the sum of its open-loop increments, corrections left out.
        if self._prev_out_K is not None and check.temps_finite:
            self._model_path_K += check.temp_engine_out_model_K - self._prev_out_K
        corrected = check.temp_engine_out_corrected_K
        self._prev_out_K = corrected if corrected is not None else check.temp_engine_out_model_K
        if not math.isfinite(self._prev_out_K):
            self._prev_out_K = None
        if raw is not None:
            self._frozen.update(t_ns, raw, self._model_path_K, flowing)
        measured = tick.measurement_K
        self._sigma = check.sigma_K
        faults = tick.faults
        fuel = _fuel_burning(tick.inputs)
        ambient = tick.inputs.get("temp_ambient_K")
        ambient_K = float(ambient) if is_number(ambient) else self.params.conservative_ambient_K
        reference = check.temp_engine_out_reference_K
        arb = self._arbiter.update(
            t_ns,
            self._sensor_K(t_ns, faults) if check.temps_finite else None,
            self._jump_active(t_ns),
            check.temp_engine_out_model_K,
            reference,
            fuel,
            self._fuel_s,
            ambient_K,
        )
        arbitration = arb.reason if arb.raised or arb.cleared else ""
        to_reference = arb.raised and arb.to_reference
        if arb.suspect:
            faults |= FaultFlag.COOLANT_SENSOR_IRRATIONAL
            measured = None
        status = self._monitor.update(t_ns, check, measured)
        self._divergence = status.divergence_active
        reinit_K: float | None = None
        if status.invalid:
            self._model_invalid.trigger(t_ns)
            faults |= FaultFlag.MODEL_STATE_INVALID
            reinit_K = tick.initial_temp_K
        elif status.diverged and measured is not None:
            believed, why = self._arbiter.believe(
                measured, check.temp_engine_out_model_K, reference, fuel
            )
            if believed:
                reinit_K = measured
                arbitration = f"re-initialised from the sensor: {why}"
            else:
                self._arbiter.accuse(why)
                to_reference = True
                faults |= FaultFlag.COOLANT_SENSOR_IRRATIONAL
                measured = None
                arbitration = why
        if status.divergence_active:
            faults |= FaultFlag.MODEL_DIVERGENCE
        if self._frozen.frozen(t_ns):
            faults |= FaultFlag.COOLANT_SENSOR_FAULT
            measured = None
        faults |= self._state_checks.faults(
            check.facts, fuel, self._fuel_s, ambient_K, self._burn_s
        )
        beyond = (False, False, False, False)
        if check.outputs_K is not None and check.facts is not None:
            p = self.params.arbitration
            warm = self._fuel_s >= p.warm_fuel_s
            beyond = beyond_bounds(
                check.outputs_K,
                check.sigma_K,
                check.facts.head_coolant_K,
                ambient_K - p.ambient_margin_K if warm else None,
                fuel,
                p.sigma_factor,
                self._burn_s >= p.metal_settle_s,
            )
            if any(beyond):
                faults |= FaultFlag.OUTPUT_BEYOND_PHYSICS
        mode, qualifiers, margin = self._publish(t_ns, faults, bool(tick.substituted))
        if any(beyond):
            qualifiers = Qualifiers(
                *(
                    Qualifier.DEGRADED if out and q is Qualifier.VALID else q
                    for q, out in zip(_fields(qualifiers), beyond, strict=True)
                )
            )
        verdict = replace(
            tick,
            mode=mode,
            faults=faults,
            qualifiers=qualifiers,
            valve_bridge_margin_K=margin,
            reinit_K=reinit_K,
            reinit_from_scratch=status.invalid,
            measurement_K=measured if reinit_K is None else None,
            reason=status.reason,
            arbitration=arbitration,
            reinit_to_reference=to_reference and reinit_K is None,
        )
        self._last = verdict
        return verdict

    def _count_fuel(self, t_ns: int, inputs: Mapping[str, SiValue]) -> None:
        """Seconds of fuel burnt since the engine started (0 while it stands)."""
        burning = _fuel_burning(inputs)
        if inputs.get("engine_running") is not True:
            self._fuel_s = 0.0
        elif self._fuel_prev_ns is not None and burning:
            self._fuel_s += (t_ns - self._fuel_prev_ns) / _NS
        if not burning:
            self._burn_s = 0.0
        elif self._fuel_prev_ns is not None:
            self._burn_s += (t_ns - self._fuel_prev_ns) / _NS
        self._fuel_prev_ns = t_ns

    def _jump_active(self, t_ns: int) -> bool:
        hold = self._signals["temp_coolant_engine_out_K"].rate_hold
        return hold is not None and hold.active(t_ns)

    def _sensor_K(self, t_ns: int, faults: int) -> float | None:
        """The latest usable coolant reading for the arbitration: in range, not held by the
        rate check, the message alive and intact; the arbitration's own verdict aside."""
        if self._usable("temp_coolant_engine_out_K", t_ns, faults, _COOLANT_DATA):
            value = self._signals["temp_coolant_engine_out_K"].value
            return float(value) if is_number(value) else None
        return None

    def _latest_ns(self) -> int:
        if self._last is not None:
            return self._last.t_ns
        return self._start_ns if self._start_ns is not None else 0

    def summary(self, t_ns: int | None = None) -> dict[str, object]:
        """Counts and durations per fault and mode (see :class:`FaultStatistics`)."""
        if self._last is not None:
            self.statistics.record(self._last.t_ns, self._last.faults, self._last.mode)
        return self.statistics.summary(t_ns)

    def _publish(
        self, t_ns: int, faults: FaultFlag, substituted: bool
    ) -> tuple[ServiceMode, Qualifiers, float]:
        """Mode (with hysteresis), qualifiers and valve-bridge margin for these faults."""
        if not self._initialised:
            target = ServiceMode.INIT
        elif faults & _FALLBACK_FAULTS:
            target = ServiceMode.FALLBACK
        elif faults or substituted:
            target = ServiceMode.DEGRADED
        else:
            target = ServiceMode.NORMAL
        mode = self._mode.update(target, t_ns) if self._initialised else target
        base = QUALIFIER_OF_MODE[mode]
        coolant_q = base
        if mode is not ServiceMode.INIT and faults & (
            COOLANT_SENSOR_FAULTS | FaultFlag.MODEL_DIVERGENCE
        ):
            coolant_q = Qualifier.SUBSTITUTE
        margin = self.params.fallback_valve_bridge_margin_K if mode is ServiceMode.FALLBACK else 0.0
        coolant_q = max(base, coolant_q)
        if self.sigma_rule is None:
            return mode, Qualifiers(base, base, coolant_q, base), margin
        return mode, self.sigma_rule.qualifiers((base, base, coolant_q, base), self._sigma), margin

    def _usable(self, name: str, t_ns: int, faults: int, blocking: int) -> bool:
        s = self._signals[name]
        m = self._source_of.get(name)
        if m is None or m.timed_out or m.e2e_fault:
            return False
        return s.good_ns is not None and not s.faulty(t_ns) and not faults & blocking

    def _measurement_K(self, t_ns: int, faults: int) -> float | None:
        s = self._signals["temp_coolant_engine_out_K"]
        if self._usable("temp_coolant_engine_out_K", t_ns, faults, _COOLANT_SENSOR):
            return float(s.value) if is_number(s.value) else None
        return None

    def _inputs(self, t_ns: int, faults: int) -> tuple[dict[str, SiValue], tuple[str, ...]]:
        p = self.params
        sig = self._signals
        substituted: list[str] = []
        inputs: dict[str, SiValue] = {}
        constants = self.constants
        if self._usable("engine_speed_rad_s", t_ns, faults, _ENGINE) and self._usable(
            "bmep_Pa", t_ns, faults, _ENGINE
        ):
            inputs["engine_speed_rad_s"] = sig["engine_speed_rad_s"].value
            inputs["bmep_Pa"] = sig["bmep_Pa"].value
            running = sig["engine_running"].value
            source = self._source_of.get("engine_running")
            if source is None or source.timed_out or source.e2e_fault:
                running = None  # taken as running: errs hot
            inputs["engine_running"] = bool(running) if running is not None else True
            if self._combination.suspect:
                # Contradicting engine signals, not yet debounced: assume it runs (errs hot)
                # and say so (DEGRADED) until the verdict is in.
                inputs["engine_running"] = True
                substituted.append("engine_running")
        else:
            inputs["engine_speed_rad_s"] = p.fallback_engine_speed_rad_s
            inputs["bmep_Pa"] = p.fallback_bmep_Pa
            inputs["engine_running"] = True
            substituted += ["engine_speed_rad_s", "bmep_Pa", "engine_running"]
        if self._usable("vehicle_speed_m_s", t_ns, faults, _VEHICLE_SPEED):
            inputs["vehicle_speed_m_s"] = sig["vehicle_speed_m_s"].value
        else:
            inputs["vehicle_speed_m_s"] = 0.0
            substituted.append("vehicle_speed_m_s")
        if self._usable("temp_ambient_K", t_ns, faults, _AMBIENT):
            inputs["temp_ambient_K"] = sig["temp_ambient_K"].value
        elif "temp_ambient_K" in constants:  # a fixed ambient is a guess: DEGRADED
            inputs["temp_ambient_K"] = constants["temp_ambient_K"]
            substituted.append("temp_ambient_K")
        else:
            inputs["temp_ambient_K"] = self._held_ambient_K(t_ns)
            substituted.append("temp_ambient_K")
        for name, substitute in (("coolant_pump_duty", None), ("fan_duty", 0.0)):
            if name in constants:
                inputs[name] = constants[name]
            elif self._usable(name, t_ns, faults, _COOLANT_DATA):
                inputs[name] = sig[name].value
            else:
                inputs[name] = substitute
                substituted.append(name)
        return inputs, tuple(substituted)

    def _held_ambient_K(self, t_ns: int) -> float:
        s = self._signals["temp_ambient_K"]
        hold_ns = round(self.params.ambient_hold_s * _NS)
        if s.good_ns is not None and is_number(s.value) and t_ns - s.good_ns <= hold_ns:
            return float(s.value)
        return self.params.conservative_ambient_K
