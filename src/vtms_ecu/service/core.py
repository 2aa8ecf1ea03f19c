"""The deterministic heart of the service: frames in, supervision, model step, frames out.

:class:`ServiceCore` never reads a clock and never touches a bus. The shell (the daemon, the
demo, replay) hands it each received frame with its time (:meth:`ServiceCore.on_frame`) and
calls :meth:`ServiceCore.tick` at each scheduled tick time; ``tick`` returns the output frames
due at that time. The same frames and times give the same outputs, bit for bit.

Per frame: E2E check and decode, SI conversion, then the supervisor's verdict
(:mod:`vtms_ecu.service.inputs`). Per tick: the supervisor's verdict (faults, mode, qualifiers,
model inputs with substitutes), one model step over the time since the previous tick, and the
outputs ``VirtualTemps``/``VirtualTempStatus``/``VirtualTempSigma`` when their DBC cycle time
is due (:mod:`vtms_ecu.service.outputs`). Each step's sigma of every output (the observer's
covariance with the vehicle file's parameter uncertainty, plus its structure error) goes to
the supervision, which degrades an output whose sigma is above its limit.

Before the supervision leaves INIT the model does not run: the frames carry the latest
measured coolant (else ambient) temperature with qualifier NotAvailable and no sigma; the start
waits for a plausible coolant value and logs once, per cause, what it waits for. The start plan
(:mod:`vtms_ecu.persistence.warmstart`; with a state file from the start hook) gives the
initial state and the 1-sigma of each node, which seeds the observer's covariance; an output
whose sigma is above its limit is published Degraded at best (:mod:`vtms_ecu.supervision.sigma`),
so each output converges on its own. A model state that is not finite or leaves its bounds is
re-initialised (and reported to the supervisor: ModelStateInvalid, fallback).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Iterator, Mapping
from types import MappingProxyType

import can
import numpy as np
from cantools.database import Database

from vtms_ecu.canio.dbc import load_database
from vtms_ecu.canio.faults import FaultFlag, Qualifier, ServiceMode
from vtms_ecu.canio.units import K_to_degc
from vtms_ecu.config import ServiceConfig
from vtms_ecu.errors import ConfigError
from vtms_ecu.inputmap import InputMap, load_input_map
from vtms_ecu.model.cooldown import CoolDown
from vtms_ecu.model.linalg import FloatArray
from vtms_ecu.model.network import Inputs, Model, State
from vtms_ecu.model.observer import Observer, hot_state, reinitialise
from vtms_ecu.model.output_sigma import OutputSigma
from vtms_ecu.model.params import (
    COOLANT,
    ENGINE_OUTLET,
    HEAD_JACKET,
    N_NODES,
    NODE_INDEX,
    OIL,
    SOLIDS,
    VALVE_BRIDGE,
    ThermalParams,
)
from vtms_ecu.model.reference import OpenLoopReference
from vtms_ecu.model.uncertainty import OUTPUT_NODES as SIGMA_NODES
from vtms_ecu.persistence.warmstart import StartKind, StartParams, StartPlan, plan_start
from vtms_ecu.supervision.arbitration import StateFacts
from vtms_ecu.supervision.inputs import InputSource
from vtms_ecu.supervision.model_monitor import ModelCheck
from vtms_ecu.supervision.sigma import NOT_AVAILABLE, OutputConvergence, OutputSigmas, SigmaRule
from vtms_ecu.supervision.supervisor import (
    Qualifiers,
    SupervisionParams,
    Supervisor,
    TickVerdict,
)
from vtms_ecu.vehicle import Vehicle, load_vehicle

from .inputs import MappedInputs, Receiver, si_limits
from .logfmt import RateLimiter
from .outputs import OUTPUT_NODES, OutputFrames
from .status import CoreSnapshot, CoreStatus, StartHook, measured_ambient, running_inputs

__all__ = [
    "OUTPUT_NODES",
    "CoreSnapshot",
    "CoreStatus",
    "ServiceCore",
    "drive_frames",
    "supervision_params_for",
]

_log = logging.getLogger(__name__)
_NS = 1_000_000_000
#: A pause of the inputs longer than this is a discontinuity when driving the core from
#: recorded frames (the same default as the log readers' limit).
GAP_LIMIT_S = 10.0

#: Bounds of every node of a sane model state [K]: far beyond any engine, short of nonsense.
STATE_BOUNDS_K = (150.0, 2000.0)
_INVALID = ModelCheck(math.nan, False, False, math.nan, math.nan)
#: While one of these is set the sensor is not trusted: the open-loop reference is not re-seeded.
_UNTRUSTED = FaultFlag.COOLANT_SENSOR_IRRATIONAL | FaultFlag.COOLANT_SENSOR_FAULT


#: A solid whose share of the wall heat is at least this is heated from the gas side above
#: all: it cannot sit below its coolant while fuel burns. Solids with a smaller share (the
#: head body) are heated mostly by conduction and lose heat to the oil, which in a warm-up is
#: colder than the coolant: they may sit a little below it (docs/arbitration.md).
WALL_HEATED_SHARE_MIN = 0.25


def metal_coolant_pairs(params: ThermalParams) -> tuple[tuple[int, int], ...]:
    """(metal, coolant) node pairs the state check compares: each solid heated from the gas
    side above all (:data:`WALL_HEATED_SHARE_MIN`), the valve bridge aside (checked on its
    own), with every coolant node it gives heat to."""
    heated = {node for node, share in params.heat_input.split if share >= WALL_HEATED_SHARE_MIN}
    solids = {NODE_INDEX[n] for n in SOLIDS} - {VALVE_BRIDGE}
    coolant = {NODE_INDEX[n] for n in COOLANT}
    return tuple(
        sorted(
            {
                (c.node_a, c.node_b)
                for c in params.convection
                if c.node_a in heated & solids and c.node_b in coolant
            }
        )
    )


def state_facts(temps: FloatArray, pairs: tuple[tuple[int, int], ...]) -> StateFacts:
    """What the supervision's state checks need of ``temps`` [K]."""
    lead = min((float(temps[a] - temps[b]) for a, b in pairs), default=math.inf)
    return StateFacts(
        float(temps[VALVE_BRIDGE]), float(temps[HEAD_JACKET]), lead, float(temps.min())
    )


def supervision_params_for(vehicle: Vehicle) -> SupervisionParams:
    """Supervision thresholds for one vehicle: the fallback point is rated speed, full load."""
    return SupervisionParams(
        fallback_engine_speed_rad_s=vehicle.engine.rated_speed_rad_s,
        fallback_bmep_Pa=vehicle.engine.full_load_bmep_Pa,
    )


class ServiceCore:
    """Frames in, frames out: the service without clock and bus.

    Build it with :meth:`from_config` or from loaded parts. ``period_ns`` is the tick period
    (the model step); ticks may come later than their period (the step then covers the whole
    time since the previous tick), never earlier in time than the previous one. ``inputs``
    says where the inputs come from (default: the contract's map on ``db``); the outputs
    always go out as ``db`` says.
    """

    def __init__(
        self,
        db: Database,
        vehicle: Vehicle,
        *,
        dt_s: float | None = None,
        supervision: SupervisionParams | None = None,
        inputs: InputMap | None = None,
    ) -> None:
        self.db = db
        self.vehicle = vehicle
        if inputs is None:
            inputs = load_input_map(None, db, vehicle_max_torque_Nm=vehicle.engine.max_torque_Nm)
        self.input_map = inputs
        dt = vehicle.dt_s if dt_s is None else dt_s
        if not (math.isfinite(dt) and dt > 0):
            raise ConfigError(f"dt_s: {dt!r} is not a positive number of seconds")
        self.period_ns = round(dt * _NS)
        self.dt_s = self.period_ns / _NS
        self._model = Model(vehicle.thermal)
        # State correction from the coolant sensor; its covariance carries the parameters' part.
        self._observer = Observer(self._model, uncertainty=vehicle.uncertainty)
        self._output_sigma = OutputSigma(vehicle.uncertainty)
        # The energy balance without the sensor, for the arbitration (model/reference.py).
        self._reference = OpenLoopReference(Model(vehicle.thermal))
        self._metal_pairs = metal_coolant_pairs(vehicle.thermal)
        self._supervision_params = supervision or supervision_params_for(vehicle)
        self._sigma_rule = SigmaRule.from_limits(vehicle.uncertainty.limits_K)
        self._supervisor = self._new_supervisor()
        self._cooldown: CoolDown | None = None
        self._outputs = OutputFrames(db, self.period_ns)
        self._limiter = RateLimiter(_log)
        self._count: dict[str, int] = {}
        self._receiver = Receiver(inputs, vehicle, self._supervisor, self._count, self._limiter)
        self._count.update(
            dict.fromkeys(
                (
                    *self._receiver.counter_keys,
                    "tick.count",
                    "tick.deadline_missed",
                    "model.steps",
                    "model.start",
                    "model.reinit",
                    "model.to_reference",
                    "gap.cool_down",
                    "gap.restart",
                    "tx.encode_error",
                    *self._outputs.counter_keys,
                ),
                0,
            )
        )
        self._decoder = self._receiver.decoder
        self._poller = self._receiver.inputs.poller
        self._latest = MappingProxyType(self._receiver.latest)
        self._state: State | None = None
        self._restored: State | None = None
        self._last_tick_ns: int | None = None
        self._lag_ns = 0
        self._external_faults = FaultFlag(0)
        self._published: dict[int, can.Message] = {}  # frame ID -> latest frame published
        self._innovation_K = math.nan  # the observer's latest measured - predicted
        self._verdict: TickVerdict | None = None
        self._temps_K: dict[str, float] = {}
        self._model_sigma_K: list[float] | None = None  # OutputSigmas order; None: no model
        self._sigmas_K = NOT_AVAILABLE
        self._start_hook: StartHook | None = None
        self._restored_bias = 0.0
        self._start_kind: StartKind | None = None
        self._waiting_for = ""

    @classmethod
    def from_config(cls, config: ServiceConfig) -> ServiceCore:
        """Load the DBC, the vehicle and the input map named by ``config`` (packaged ones by
        default)."""
        db = load_database(config.dbc)
        vehicle = load_vehicle(config.vehicle)
        inputs = load_input_map(
            config.inputs, db, vehicle_max_torque_Nm=vehicle.engine.max_torque_Nm
        )
        return cls(db, vehicle, dt_s=config.dt_s, inputs=inputs)

    # ------------------------------------------------------------------ inputs
    @property
    def receive_ids(self) -> frozenset[int] | None:
        """The CAN IDs of the input messages; None when too many to list (J1939 wildcards)."""
        return self._receiver.inputs.receive_ids()

    def can_filters(self) -> list[dict[str, int | bool]]:
        """Kernel receive filters for the input IDs only (python-can ``can_filters``)."""
        return self._receiver.inputs.can_filters()

    def on_frame(self, msg: can.Message, t_ns: int) -> bool:
        """Account for one received frame at ``t_ns``; True if its values were used."""
        return self._receiver.on_frame(msg, t_ns)

    @property
    def mapped_inputs(self) -> MappedInputs:
        """The input map's frame path (decoder, expressions, poller)."""
        return self._receiver.inputs

    @property
    def polling(self) -> bool:
        """True when inputs are polled (OBD-II): the shell calls :meth:`poll`."""
        return self._poller is not None

    def poll(self, t_ns: int) -> list[can.Message]:
        """The polling frames to send at ``t_ns`` (requests, ISO-TP flow control)."""
        return self._poller.due(t_ns) if self._poller is not None else []

    def next_poll_ns(self) -> int | None:
        """When :meth:`poll` has something to send next; None: nothing scheduled."""
        return self._poller.next_due_ns() if self._poller is not None else None

    @property
    def latest_inputs(self) -> Mapping[str, object]:
        """Live view: the latest used value of each model input (SI; NaN: not available)."""
        return self._latest

    def on_data(
        self,
        arbitration_id: int,
        data: bytes | bytearray,
        t_ns: int,
        is_extended: bool = False,
        is_fd: bool = False,
    ) -> bool:
        """:meth:`on_frame` for a bare (ID, payload); never raises on any payload (a CAN FD
        frame on an input ID is rejected, ``rx.fd_frame``)."""
        return self._receiver.on_data(arbitration_id, data, t_ns, is_extended, is_fd)

    # ------------------------------------------------------------------ ticks
    def tick(self, t_ns: int, lag_ns: int = 0, deadline_missed: bool = False) -> list[can.Message]:
        """Run the tick scheduled at ``t_ns``; the output frames due now, stamped ``t_ns``.

        ``lag_ns`` is how late the shell started this tick (published as LoopLag);
        ``deadline_missed`` says that the previous tick overran its deadline.
        """
        last = self._last_tick_ns
        if last is not None and t_ns < last:
            raise ValueError(f"tick at {t_ns} ns is before the previous tick at {last} ns")
        self._count["tick.count"] += 1
        if deadline_missed:
            self._count["tick.deadline_missed"] += 1
        self._lag_ns = max(int(lag_ns), 0)
        sup = self._supervisor
        if self._state is None:
            hook = self._start_hook
            sup.unmeasured_start = self._restored is not None or (
                hook is not None and hook.has_stored_state
            )
        verdict = sup.on_tick(t_ns, deadline_missed)
        for name in verdict.timed_out:
            self._decoder.reset(name)
        if verdict.start_model and self._state is None:
            self._start_model(verdict, t_ns)
            verdict = sup.on_start(t_ns)
        elif self._state is not None and last is not None and t_ns > last:
            if self._start_kind is StartKind.UNCHECKED and verdict.measurement_K is not None:
                self._recheck(verdict, t_ns)
            verdict = self._step((t_ns - last) / _NS, verdict, t_ns)
        elif self._state is None:
            self._log_waiting(t_ns)
        self._last_tick_ns = t_ns
        if self._start_hook is not None:
            self._start_hook.on_verdict(verdict)
        self._verdict = verdict
        self._temps_K = self._outputs.published_temps(self._state, verdict)
        self._sigmas_K = self._outputs.published_sigmas(self._model_sigma_K, verdict)
        frames = self._outputs.due(
            t_ns,
            verdict,
            self._temps_K,
            self._sigmas_K,
            self._external_faults,
            self._lag_ns,
            self._count,
            self._limiter,
        )
        for frame in frames:
            self._published[frame.arbitration_id] = frame
        return frames

    def published(self) -> tuple[can.Message, ...]:
        """The latest frame of each output message, as published (for metrics and views,
        which decode them with the DBC as any receiver would)."""
        return tuple(self._published.values())

    def observer_figures(self) -> dict[str, float]:
        """The observer now: ``innovation_K`` (latest measured - predicted; NaN open loop),
        ``heat_bias`` (estimated relative wall-heat error), ``updates`` and ``rejected``."""
        obs = self._observer
        return {
            "innovation_K": self._innovation_K,
            "heat_bias": float(obs.theta),
            "updates": float(obs.updates),
            "rejected": float(obs.rejected),
        }

    def _start_model(self, verdict: TickVerdict, t_ns: int) -> None:
        self._count["model.start"] += 1
        restored, self._restored = self._restored, None
        if restored is not None:
            tol = StartParams().sensor_tolerance_K
            plan = StartPlan(
                StartKind.WARM, restored, "restored", (tol,) * N_NODES,
                heat_bias=self._restored_bias,
            )  # fmt: skip
        elif self._start_hook is not None:
            plan = self._start_hook.initial_state(verdict, t_ns)
        else:
            if self._cooldown is None:
                self._cooldown = CoolDown(self._model)
            plan = plan_start(
                self._cooldown,
                None,
                0,
                verdict.measurement_K,
                measured_ambient(verdict),
                running=running_inputs(verdict),
            )
            _log.info(plan.log_line())
        self._apply_plan(plan, keep_heat_bias=False, t_ns=t_ns)
        _log.info(
            "model_started kind=%s initial_degC=%.1f",
            plan.kind.value,
            K_to_degc(float(plan.state.temps_K[ENGINE_OUTLET])),
        )

    def _apply_plan(self, plan: StartPlan, keep_heat_bias: bool, t_ns: int) -> None:
        self._state = plan.state
        self._reference.seed(plan.state, t_ns, plan.heat_bias)
        self._start_kind = plan.kind
        self._observer.reset(keep_heat_bias=keep_heat_bias, std_K=np.array(plan.std_K), exact=True)
        if not keep_heat_bias:
            self._observer.theta = plan.heat_bias
        self._update_sigma(plan.state)

    def _recheck(self, verdict: TickVerdict, t_ns: int) -> None:
        """The first plausible coolant value after an unchecked start (the hook decides)."""
        assert self._start_hook is not None and self._state is not None
        plan = self._start_hook.recheck(self._state, verdict, t_ns)
        if plan.kind is StartKind.WARM:
            self._start_kind = plan.kind  # confirmed: state and covariance kept
        else:
            self._count["model.reinit"] += 1
            self._apply_plan(plan, keep_heat_bias=True, t_ns=t_ns)

    def _log_waiting(self, t_ns: int) -> None:
        """One log line per cause the start waits for (not one per tick)."""
        why = self._supervisor.start_waiting_for(t_ns)
        if why == self._waiting_for:
            return
        self._waiting_for = why
        rejected = {
            status.value: n
            for (message, status), n in self._decoder.counters.items()
            if message == "CoolantData" and not status.usable and n
        }
        detail = "".join(f", {k} {n}" for k, n in sorted(rejected.items()))
        _log.warning("start waiting for %s%s", why, detail)

    def _step(self, dt_s: float, verdict: TickVerdict, t_ns: int) -> TickVerdict:
        """Model step (corrected by the observer while the sensor is plausible), then the
        model supervision; returns the verdict to publish."""
        inputs = Inputs(**verdict.inputs)  # type: ignore[arg-type]
        try:
            observed = self._observer.step(
                self._state,  # type: ignore[arg-type]
                inputs,
                dt_s,
                verdict.measurement_K,
            )
        except (ValueError, FloatingPointError, ArithmeticError) as exc:
            self._reinit(verdict, t_ns, f"step failed: {exc}")
            return self._supervisor.on_model(t_ns, _INVALID)
        self._count["model.steps"] += 1
        self._reference.step(inputs, dt_s)
        self._innovation_K = float(observed.innovation_K)
        state, info = observed.state, observed.info
        temps = state.temps_K
        lo, hi = STATE_BOUNDS_K
        sane = bool(np.all(np.isfinite(temps))) and lo <= temps.min() and temps.max() <= hi
        if not sane or not all(
            a <= temps[node] <= b for node, a, b in self._outputs.published_bounds_K
        ):
            self._reinit(verdict, t_ns, "state not finite or out of bounds")
            return self._supervisor.on_model(t_ns, _INVALID)
        sigma = self._update_sigma(state, dt_s)
        final = self._supervisor.on_model(
            t_ns,
            ModelCheck.from_step(
                temps,
                observed.predicted_K,
                info.mdot_coolant_kg_s,
                info.heat_in_J,
                info.rejected_J,
                info.stored_J,
                float(temps[ENGINE_OUTLET]),
                OutputSigmas(*sigma),
                temp_engine_out_reference_K=self._reference.engine_out_K(),
                facts=state_facts(temps, self._metal_pairs),
                outputs_K=(
                    float(temps[HEAD_JACKET]),
                    float(temps[VALVE_BRIDGE]),
                    float(temps[ENGINE_OUTLET]),
                    float(temps[OIL]),
                ),
            ),
        )
        if final.arbitration:
            self._limiter.log(
                logging.WARNING, "arbitration", t_ns, "arbitration", decision=final.arbitration
            )
        if final.reinit_K is not None:
            self._count["model.reinit"] += 1
            self._limiter.log(
                logging.WARNING, "model_reinit", t_ns, "model_reinit", reason=final.reason
            )
            if final.reinit_from_scratch:
                state = self._hot_state(final.reinit_K, inputs)
                self._observer.reset(std_K=self._lead_std_K(state))
            else:
                # Shifted onto the sensor: the metal's lead is as uncertain as it was.
                state = reinitialise(state, final.reinit_K)
                self._observer.reset(keep_heat_bias=True, std_K=self._node_std_K())
            self._update_sigma(state)
            if final.reinit_from_scratch:
                self._reference.seed(state, t_ns)
            # A re-initialisation from the sensor keeps the reference: it sided with the
            # sensor, and a shifted state (metal and thermostat moved with the coolant) is not
            # a steady point to run the energy balance from.
        elif final.reinit_to_reference and self._reference.state() is not None:
            # The sensor pulled the corrected state (and the heat bias) before it was found
            # out: back to the energy balance without it, as uncertain as the state was.
            self._count["model.to_reference"] += 1
            state = self._reference.state()  # type: ignore[assignment]
            self._observer.reset(keep_heat_bias=False, std_K=self._node_std_K())
            self._update_sigma(state)
        elif not final.faults & _UNTRUSTED:
            self._reference.reseed_due(t_ns, state, self._observer.theta)
        self._state = state
        return final

    def _reinit(self, verdict: TickVerdict, t_ns: int, reason: str) -> None:
        self._count["model.reinit"] += 1
        self._supervisor.report_model_invalid(t_ns)
        self._state = self._hot_state(verdict.initial_temp_K, Inputs(**verdict.inputs))  # type: ignore[arg-type]
        self._observer.reset(std_K=self._lead_std_K(self._state))
        self._update_sigma(self._state)
        self._reference.seed(self._state, t_ns)
        self._limiter.log(logging.ERROR, "model_reinit", t_ns, "model_reinit", reason=reason)

    # ------------------------------------------------------------------ discontinuities
    def bridge_gap(self, gap_s: float | None) -> str:
        """Continue after the inputs stopped for ``gap_s`` (None: unknown, a clock reset),
        longer than a replay's limit, as a service started again after that pause.

        With the model running and the engine reported off at the last tick, the pause is
        a key-off: the state is propagated over it with the exact cool-down
        (:class:`~vtms_ecu.model.cooldown.CoolDown`) toward the last ambient and the model
        continues from there (``"cool-down"``). Otherwise nothing is known of the pause and
        the model starts afresh from the sensor when INIT ends (``"restart"``). Either way
        supervision and E2E start again and the next tick may be at any later time;
        counters carry on, the fault statistics do not count the pause.
        """
        state, verdict = self._state, self._verdict
        ambient = verdict.inputs.get("temp_ambient_K") if verdict is not None else None
        engine_off = verdict is not None and verdict.inputs.get("engine_running") is False
        resumed: State | None = None
        if (
            state is not None
            and gap_s is not None
            and engine_off
            and isinstance(ambient, float)
            and math.isfinite(ambient)
        ):
            if self._cooldown is None:
                self._cooldown = CoolDown(self._model)
            resumed = self._cooldown.propagate(state, gap_s, ambient)
        kind = "cool-down" if resumed is not None else "restart"
        self._count["gap.cool_down" if resumed is not None else "gap.restart"] += 1
        statistics = self._supervisor.statistics
        if self._last_tick_ns is not None:
            self._supervisor.summary(self._last_tick_ns)  # the last sample, recorded
            statistics.pause(self._last_tick_ns + self.period_ns)
        self._supervisor = self._new_supervisor()
        self._supervisor.statistics = statistics
        self._receiver.restart(self._supervisor)
        self._state, self._restored = None, resumed
        self._last_tick_ns = None
        self._verdict = None
        self._observer.reset()
        self._reference.clear()
        self._model_sigma_K = None  # no model until the restart: no sigma
        _log.info(
            "discontinuity gap_s=%s action=%s", "unknown" if gap_s is None else f"{gap_s:g}", kind
        )
        return kind

    def _new_supervisor(self) -> Supervisor:
        inputs = self.input_map
        return Supervisor(
            cycle_times_ns={},
            limits=si_limits(inputs),
            params=self._supervision_params,
            sources=input_sources(inputs),
            constants={
                spec.quantity: spec.constant
                for spec in inputs.inputs.values()
                if spec.via == "constant"
            },
            sigma_rule=self._sigma_rule,
        )

    def _update_sigma(self, state: State, dt_s: float = 0.0) -> list[float]:
        """The outputs' sigmas after a step of ``dt_s`` (0: a new state)."""
        sigma = self._output_sigma.sigmas_K(self._observer, state.temps_K, dt_s)
        self._model_sigma_K = sigma
        return sigma

    def _node_std_K(self) -> FloatArray:
        return np.sqrt(self._observer.variance(list(range(N_NODES))))

    @staticmethod
    def _lead_std_K(state: State) -> FloatArray:
        """A state that errs hot by each node's lead over the engine-out coolant, the truth
        anywhere below: the RMS error of the lead, lead / sqrt(3)."""
        temps = state.temps_K
        lead: FloatArray = np.maximum(temps - float(temps[ENGINE_OUTLET]), 0.0) / math.sqrt(3.0)
        return lead

    def _hot_state(self, temp_K: float, inputs: Inputs) -> State:
        """A state from scratch that errs hot: the metal as hot above ``temp_K`` as at the
        fallback operating point (full load)."""
        p = self._supervision_params
        fallback = inputs._replace(
            engine_speed_rad_s=p.fallback_engine_speed_rad_s,
            bmep_Pa=p.fallback_bmep_Pa,
            engine_running=True,
            vehicle_speed_m_s=0.0,
        )
        return hot_state(self._model, temp_K, fallback)

    # ------------------------------------------------------------------ hooks
    def set_start_hook(self, hook: StartHook | None) -> None:
        """Let persistence plan the start when INIT ends, re-check an unchecked start and see
        every published verdict (:class:`vtms_ecu.service.persist.CorePersistence`)."""
        self._start_hook = hook

    def set_fault(self, flag: FaultFlag, active: bool = True) -> None:
        """Set or clear a fault bit owned by the shell (e.g. RESTORED_STATE_UNTRUSTED)."""
        if active:
            self._external_faults |= flag
        else:
            self._external_faults &= ~flag

    def report_restored(self, trusted: bool, t_ns: int | None = None) -> None:
        """Tell the supervision whether the restored state is trusted (untrusted: degraded)."""
        self._supervisor.report_restored(t_ns, trusted)

    def diagnostics(self) -> dict[str, object]:
        """Counts and durations per fault and mode, for the log and replay results."""
        return self._supervisor.summary(self._last_tick_ns)

    def diagnostics_line(self) -> str:
        """:meth:`diagnostics` as one log line."""
        self._supervisor.summary(self._last_tick_ns)
        return self._supervisor.statistics.log_line(self._last_tick_ns)

    def snapshot(self, t_ns: int | None = None) -> CoreSnapshot:
        """The state to persist (the model state as of the latest tick)."""
        return CoreSnapshot(
            t_ns=self._last_tick_ns if t_ns is None else t_ns,  # type: ignore[arg-type]
            vehicle_id=self.vehicle.id,
            vehicle_digest=self.vehicle.digest,
            model_state=self._state,
            supervision={"engine_running": self._engine_running()},
            heat_bias=self._observer.theta,
        )

    def _engine_running(self) -> bool:
        """The engine ran at the latest tick, as the model was told (substitutes included)."""
        v = self._verdict
        return v is not None and v.inputs.get("engine_running") is True

    def restore(self, snapshot: CoreSnapshot | State) -> None:
        """Continue from a stored model state (a :class:`CoreSnapshot` or a bare ``State``).

        Before the model started, the state is used instead of the cold start when INIT ends;
        afterwards it replaces the running state at once. Trust decisions (vehicle, age,
        cool-down during key-off) belong to the caller.
        """
        state = snapshot.model_state if isinstance(snapshot, CoreSnapshot) else snapshot
        if state is None:
            return
        bias = snapshot.heat_bias if isinstance(snapshot, CoreSnapshot) else 0.0
        temps = np.asarray(state.temps_K, dtype=np.float64)
        if temps.shape != (N_NODES,) or not np.all(np.isfinite(temps)):
            raise ValueError(f"a model state has {N_NODES} finite node temperatures")
        if self._state is None:
            self._restored = state
            self._restored_bias = bias
        else:
            self._state = state
            self._observer.reset()
            self._observer.theta = bias
            self._update_sigma(state)
            # The open-loop reference keeps its own history: a state from outside is not
            # evidence of the energy balance.

    # ------------------------------------------------------------------ readers
    @property
    def model_state(self) -> State | None:
        return self._state

    @property
    def converged(self) -> OutputConvergence:
        """Per output: the start's uncertainty is gone, i.e. the filter's own 1-sigma of its
        node (what a start plan or re-initialisation seeded, without the parameters' and the
        structure's part) is within the output's limit. Being published Valid asks more: the
        whole sigma within the limit (:attr:`Supervisor.converged`)."""
        if self._state is None:
            return self._sigma_rule.within(None)
        std = self._observer.std_K
        return self._sigma_rule.within(OutputSigmas(*(float(std[n]) for n in SIGMA_NODES)))

    @property
    def output_sigma(self) -> OutputSigmas | None:
        """Each output's 1-sigma after the latest step [K] (None: the model does not run)."""
        return None if self._model_sigma_K is None else OutputSigmas(*self._model_sigma_K)

    @property
    def heat_bias(self) -> float:
        """The observer's learned relative wall-heat error."""
        return self._observer.theta

    @property
    def mode(self) -> ServiceMode:
        return self._verdict.mode if self._verdict is not None else ServiceMode.INIT

    def counters(self) -> dict[str, int]:
        """Every counter by dotted name, E2E verdicts included (``rx.EngineData.wrong_crc``)."""
        result = dict(self._count)
        for (message, status), n in self._decoder.counters.items():
            result[f"rx.{message}.{status.value}"] = n
        if self._poller is not None:
            result.update(self._poller.counters)
            for pid, n in self._poller.pid_counts.items():
                result[f"obd.pid.{pid:02X}"] = n
        return result

    def status(self) -> CoreStatus:
        v = self._verdict
        faults = (v.faults if v is not None else FaultFlag(0)) | self._external_faults
        return CoreStatus(
            t_ns=self._last_tick_ns,
            mode=self.mode,
            faults=faults,
            qualifiers=v.qualifiers if v is not None else Qualifiers.all(Qualifier.NOT_AVAILABLE),
            temps_K=MappingProxyType(dict(self._temps_K)),
            sigmas_K=self._sigmas_K,
            loop_lag_ns=self._lag_ns,
            model_running=self._state is not None,
            inputs=MappingProxyType(dict(v.inputs)) if v is not None else MappingProxyType({}),
            substituted=v.substituted if v is not None else (),
            counters=MappingProxyType(self.counters()),
            input_age_ns=MappingProxyType(
                {
                    name: None
                    if used is None or self._last_tick_ns is None
                    else self._last_tick_ns - used
                    for name, used in self._receiver.last_used_ns.items()
                }
            ),
        )


def input_sources(input_map: InputMap) -> dict[str, InputSource]:
    """The supervision's sources for an input map: its messages, with their cycle times."""
    messages = {m.name: m for m in input_map.messages}
    sources = {}
    for name, inputs in input_map.sources().items():
        m = messages.get(name)
        if m is not None:
            sources[name] = InputSource(inputs, m.cycle_time_ns, m.timeout_ns)
        else:  # a polled PID: its age is its timeout
            assert input_map.obd is not None
            sources[name] = InputSource(inputs, timeout_ns=input_map.obd.age_limit_ns)
    return sources


def drive_frames(
    core: ServiceCore,
    frames: Iterable[tuple[can.Message, int]],
    start_ns: int | None = None,
    max_gap_s: float = GAP_LIMIT_S,
) -> Iterator[tuple[int, list[can.Message]]]:
    """Feed time-ordered ``(frame, t_ns)`` to ``core`` with ticks on its period grid.

    Ticks fall at ``start_ns + k * period_ns`` (``start_ns`` defaults to the first frame's
    time); a frame at exactly a tick time is fed before that tick. Yields ``(tick_ns,
    output frames)`` for every tick up to the first grid time at or after the last frame.
    A frame more than ``max_gap_s`` after the previous one (or the start) is a discontinuity
    (:meth:`ServiceCore.bridge_gap`): the grid restarts at it, so the ticks are bounded by
    the frames, never by the span of their times. This is how tests drive the core with
    frame timestamps.
    """
    period = core.period_ns
    limit_ns = round(max_gap_s * _NS)
    next_ns = start_ns
    last_ns = start_ns
    for msg, t_ns in frames:
        if next_ns is None:
            next_ns = t_ns
        elif last_ns is not None and t_ns - last_ns > limit_ns:
            core.bridge_gap((t_ns - last_ns) / _NS)
            next_ns = t_ns
        while next_ns < t_ns:
            yield next_ns, core.tick(next_ns)
            next_ns += period
        core.on_frame(msg, t_ns)
        last_ns = t_ns
    if next_ns is not None:
        yield next_ns, core.tick(next_ns)
