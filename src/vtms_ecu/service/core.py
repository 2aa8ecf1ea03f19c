"""The deterministic heart of the service: frames in, supervision, model step, frames out.

:class:`ServiceCore` never reads a clock and never touches a bus. The shell (the daemon, the
demo, replay) hands it each received frame with its time (:meth:`ServiceCore.on_frame`) and
calls :meth:`ServiceCore.tick` at each scheduled tick time; ``tick`` returns the output frames
due at that time. The same frames and times give the same outputs, bit for bit.

Per frame: E2E check and decode (:class:`~vtms_ecu.canio.codec.InputDecoder`), SI conversion,
then the supervisor's verdict. Per tick: the supervisor's verdict (faults, mode, qualifiers,
model inputs with substitutes), one model step over the time since the previous tick, and the
outputs ``VirtualTemps``/``VirtualTempStatus`` when their DBC cycle time is due.

Before the supervision leaves INIT the model does not run: the frames carry the cold-start
temperature estimate with qualifier NotAvailable. A model state that is not finite or leaves
its bounds is re-initialised (and reported to the supervisor: ModelStateInvalid, fallback).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import can
import numpy as np
from cantools.database import Database

from vtms_ecu.canio.codec import EncodeError, FrameEncoder, InputDecoder, make_encoder, si_inputs
from vtms_ecu.canio.dbc import INPUT_MESSAGES, OUTPUT_MESSAGES, load_database
from vtms_ecu.canio.faults import FaultFlag, Qualifier, ServiceMode
from vtms_ecu.canio.units import ZERO_DEGC_K, K_to_degc
from vtms_ecu.config import ServiceConfig
from vtms_ecu.errors import ConfigError
from vtms_ecu.model.network import Inputs, Model, State
from vtms_ecu.model.params import ENGINE_OUTLET, HEAD_JACKET, N_NODES, OIL, VALVE_BRIDGE
from vtms_ecu.supervision.supervisor import (
    INPUT_SIGNALS,
    Qualifiers,
    SupervisionParams,
    Supervisor,
    TickVerdict,
)
from vtms_ecu.vehicle import Vehicle, load_vehicle

from .logfmt import RateLimiter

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
_MS_PER_NS = 1e-6

#: Published virtual temperatures: SI name -> (model node, DBC signal).
OUTPUT_NODES: dict[str, tuple[int, str]] = {
    "temp_stagnant_coolant_K": (HEAD_JACKET, "StagnantCoolantTemp"),
    "temp_valve_bridge_K": (VALVE_BRIDGE, "ValveBridgeTemp"),
    "temp_coolant_engine_out_model_K": (ENGINE_OUTLET, "CoolantTempEngineOutModel"),
    "temp_oil_K": (OIL, "OilTempModel"),
}
#: Bounds of every node of a sane model state [K]: far beyond any engine, short of nonsense.
STATE_BOUNDS_K = (150.0, 2000.0)
_LOOP_LAG_MAX_MS = 6553.5


def supervision_params_for(vehicle: Vehicle) -> SupervisionParams:
    """Supervision thresholds for one vehicle: the fallback point is rated speed, full load."""
    return SupervisionParams(
        fallback_engine_speed_rad_s=vehicle.engine.rated_speed_rad_s,
        fallback_bmep_Pa=vehicle.engine.full_load_bmep_Pa,
    )


@dataclass(frozen=True)
class CoreSnapshot:
    """What must survive a restart: the model state and the vehicle it belongs to.

    ``model_state`` is None while the model has not started. ``supervision`` is reserved for
    supervision state that must survive (None in this version).
    """

    t_ns: int
    vehicle_id: str
    vehicle_digest: str
    model_state: State | None
    supervision: Mapping[str, object] | None = None


@dataclass(frozen=True)
class CoreStatus:
    """The core after its latest tick, for the terminal view, metrics and replay.

    ``temps_K`` are the published virtual temperatures by SI name (:data:`OUTPUT_NODES`), as
    published (the cold-start estimate during INIT). ``counters`` is a copy.
    """

    t_ns: int | None
    mode: ServiceMode
    faults: FaultFlag
    qualifiers: Qualifiers
    temps_K: Mapping[str, float]
    loop_lag_ns: int
    model_running: bool
    inputs: Mapping[str, float | bool | None]
    substituted: tuple[str, ...]
    counters: Mapping[str, int]


@dataclass
class _Output:
    encoder: FrameEncoder
    cycle_ns: int
    next_due_ns: int | None = None
    counter_key: str = field(default="")


class ServiceCore:
    """Frames in, frames out: the service without clock and bus.

    Build it with :meth:`from_config` or from loaded parts. ``period_ns`` is the tick period
    (the model step); ticks may come later than their period (the step then covers the whole
    time since the previous tick), never earlier in time than the previous one.
    """

    def __init__(
        self,
        db: Database,
        vehicle: Vehicle,
        *,
        dt_s: float | None = None,
        supervision: SupervisionParams | None = None,
    ) -> None:
        self.db = db
        self.vehicle = vehicle
        dt = vehicle.dt_s if dt_s is None else dt_s
        if not (math.isfinite(dt) and dt > 0):
            raise ConfigError(f"dt_s: {dt!r} is not a positive number of seconds")
        self.period_ns = round(dt * _NS)
        self.dt_s = self.period_ns / _NS
        self._model = Model(vehicle.thermal)
        self._decoder = InputDecoder(db)
        cycle_ns = {
            name: int(db.get_message_by_name(name).cycle_time) * 1_000_000
            for name in (*INPUT_MESSAGES, *OUTPUT_MESSAGES)
        }
        self._supervisor = Supervisor(
            cycle_times_ns={name: cycle_ns[name] for name in INPUT_MESSAGES},
            limits=_si_limits(db),
            params=supervision or supervision_params_for(vehicle),
        )
        self._outputs = {
            name: _Output(make_encoder(db, name), cycle_ns[name], counter_key=f"tx.{name}")
            for name in OUTPUT_MESSAGES
        }
        for name, out in self._outputs.items():
            if out.cycle_ns % self.period_ns:
                raise ConfigError(
                    f"dt_s: {self.dt_s:g} s does not divide the {out.cycle_ns / 1e6:g} ms "
                    f"cycle time of {name}"
                )
        temps_message = db.get_message_by_name("VirtualTemps")
        #: DBC range of each published temperature [degC]; a state beyond it is invalid.
        self._ranges = {s.name: (float(s.minimum), float(s.maximum)) for s in temps_message.signals}
        self._published_bounds_K = tuple(
            (node, *(b + ZERO_DEGC_K for b in self._ranges[signal]))
            for node, signal in OUTPUT_NODES.values()
        )
        self._count: dict[str, int] = {
            key: 0
            for key in (
                "rx.total",
                "rx.used",
                "rx.rejected",
                "rx.not_input",
                "rx.error_frame",
                "rx.remote_frame",
                *(f"rx.{m}.implausible" for m in INPUT_MESSAGES),
                "tick.count",
                "tick.deadline_missed",
                "model.steps",
                "model.start",
                "model.reinit",
                "tx.encode_error",
                *(out.counter_key for out in self._outputs.values()),
            )
        }
        self._limiter = RateLimiter(_log)
        self._state: State | None = None
        self._restored: State | None = None
        self._last_tick_ns: int | None = None
        self._lag_ns = 0
        self._external_faults = FaultFlag(0)
        self._verdict: TickVerdict | None = None
        self._temps_K: dict[str, float] = {}

    @classmethod
    def from_config(cls, config: ServiceConfig) -> ServiceCore:
        """Load the DBC and the vehicle named by ``config`` (packaged ones by default)."""
        return cls(load_database(config.dbc), load_vehicle(config.vehicle), dt_s=config.dt_s)

    # ------------------------------------------------------------------ inputs
    @property
    def receive_ids(self) -> tuple[int, ...]:
        """The CAN IDs of the input messages."""
        return self._decoder.receive_ids

    def can_filters(self) -> list[dict[str, int | bool]]:
        """Kernel receive filters for the input IDs only (python-can ``can_filters``)."""
        return self._decoder.can_filters()

    def on_frame(self, msg: can.Message, t_ns: int) -> bool:
        """Account for one received frame at ``t_ns``; True if its values were used."""
        if msg.is_error_frame:
            self._count["rx.error_frame"] += 1
            return False
        if msg.is_remote_frame:
            self._count["rx.remote_frame"] += 1
            return False
        return self.on_data(msg.arbitration_id, msg.data, t_ns, msg.is_extended_id)

    def on_data(
        self, arbitration_id: int, data: bytes | bytearray, t_ns: int, is_extended: bool = False
    ) -> bool:
        """:meth:`on_frame` for a bare (ID, payload); never raises on any payload."""
        count = self._count
        count["rx.total"] += 1
        decoded = self._decoder.decode(arbitration_id, data, t_ns, is_extended)
        if decoded is None:
            count["rx.not_input"] += 1
            return False
        name = decoded.message
        if not decoded.status.usable:
            count["rx.rejected"] += 1
            self._supervisor.on_frame(name, t_ns, False, {})
            self._limiter.log(
                logging.WARNING,
                (name, decoded.status),
                t_ns,
                "frame_rejected",
                message=name,
                status=decoded.status.value,
            )
            return False
        verdict = self._supervisor.on_frame(name, t_ns, True, si_inputs(decoded.values))
        count["rx.used"] += 1
        if verdict.rejected_signals:
            count[f"rx.{name}.implausible"] += 1
            self._limiter.log(
                logging.WARNING,
                (name, "implausible"),
                t_ns,
                "signal_implausible",
                message=name,
                signals=",".join(verdict.rejected_signals),
            )
        return True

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
        verdict = self._supervisor.on_tick(t_ns, deadline_missed)
        for name in verdict.timed_out:
            self._decoder.reset(name)
        if verdict.start_model and self._state is None:
            self._start_model(verdict, t_ns)
        elif self._state is not None and last is not None and t_ns > last:
            self._step((t_ns - last) / _NS, verdict, t_ns)
        self._last_tick_ns = t_ns
        self._verdict = verdict
        self._temps_K = self._published_temps(verdict)
        return self._due_frames(t_ns, verdict)

    def _start_model(self, verdict: TickVerdict, t_ns: int) -> None:
        self._count["model.start"] += 1
        restored, self._restored = self._restored, None
        self._state = restored if restored is not None else State.uniform(verdict.initial_temp_K)
        _log.info(
            "model_started restored=%s initial_degC=%.1f",
            restored is not None,
            K_to_degc(float(self._state.temps_K[ENGINE_OUTLET])),
        )

    def _step(self, dt_s: float, verdict: TickVerdict, t_ns: int) -> None:
        inputs = Inputs(**verdict.inputs)  # type: ignore[arg-type]
        try:
            state, _info = self._model.step(self._state, inputs, dt_s)  # type: ignore[arg-type]
        except (ValueError, FloatingPointError, ArithmeticError) as exc:
            self._reinit(verdict, t_ns, f"step failed: {exc}")
            return
        self._count["model.steps"] += 1
        temps = state.temps_K
        lo, hi = STATE_BOUNDS_K
        sane = bool(np.all(np.isfinite(temps))) and lo <= temps.min() and temps.max() <= hi
        if not sane or not all(a <= temps[node] <= b for node, a, b in self._published_bounds_K):
            self._reinit(verdict, t_ns, "state not finite or out of bounds")
            return
        self._state = state

    def _reinit(self, verdict: TickVerdict, t_ns: int, reason: str) -> None:
        self._count["model.reinit"] += 1
        self._supervisor.report_model_invalid(t_ns)
        self._state = State.uniform(verdict.initial_temp_K)
        self._limiter.log(logging.ERROR, "model_reinit", t_ns, "model_reinit", reason=reason)

    def _published_temps(self, verdict: TickVerdict) -> dict[str, float]:
        if self._state is None:
            return {name: verdict.initial_temp_K for name in OUTPUT_NODES}
        temps = self._state.temps_K
        return {name: float(temps[node]) for name, (node, _signal) in OUTPUT_NODES.items()}

    def _due_frames(self, t_ns: int, verdict: TickVerdict) -> list[can.Message]:
        frames: list[can.Message] = []
        for name, out in self._outputs.items():
            if out.next_due_ns is not None and t_ns < out.next_due_ns:
                continue
            due = t_ns if out.next_due_ns is None else out.next_due_ns + out.cycle_ns
            out.next_due_ns = due if due > t_ns else t_ns + out.cycle_ns
            try:
                payload = out.encoder.encode(self._values(name, verdict))
            except EncodeError as exc:  # cannot happen with clamped values; never fatal
                self._count["tx.encode_error"] += 1
                self._limiter.log(
                    logging.ERROR, ("encode", name), t_ns, "encode_error", message=name, error=exc
                )
                continue
            self._count[out.counter_key] += 1
            frames.append(
                can.Message(
                    timestamp=t_ns / _NS,
                    arbitration_id=out.encoder.frame_id,
                    is_extended_id=out.encoder.is_extended,
                    data=payload,
                )
            )
        return frames

    def _values(self, name: str, verdict: TickVerdict) -> dict[str, float]:
        if name == "VirtualTemps":
            return {
                signal: _clamp_degc(self._temps_K[si], self._ranges[signal])
                for si, (_node, signal) in OUTPUT_NODES.items()
            }
        q = verdict.qualifiers
        return {
            "StagnantCoolantTempQual": int(q.stagnant_coolant),
            "ValveBridgeTempQual": int(q.valve_bridge),
            "CoolantTempEngineOutModelQual": int(q.coolant_engine_out_model),
            "ServiceMode": int(verdict.mode),
            "FaultFlags": int(verdict.faults | self._external_faults),
            "LoopLag": min(round(self._lag_ns * _MS_PER_NS, 1), _LOOP_LAG_MAX_MS),
        }

    # ------------------------------------------------------------------ hooks
    def set_fault(self, flag: FaultFlag, active: bool = True) -> None:
        """Set or clear a fault bit owned by the shell (e.g. RESTORED_STATE_UNTRUSTED)."""
        if active:
            self._external_faults |= flag
        else:
            self._external_faults &= ~flag

    def snapshot(self, t_ns: int | None = None) -> CoreSnapshot:
        """The state to persist (the model state as of the latest tick)."""
        return CoreSnapshot(
            t_ns=self._last_tick_ns if t_ns is None else t_ns,  # type: ignore[arg-type]
            vehicle_id=self.vehicle.id,
            vehicle_digest=self.vehicle.digest,
            model_state=self._state,
        )

    def restore(self, snapshot: CoreSnapshot | State) -> None:
        """Continue from a stored model state (a :class:`CoreSnapshot` or a bare ``State``).

        Before the model started, the state is used instead of the cold start when INIT ends;
        afterwards it replaces the running state at once. Trust decisions (vehicle, age,
        cool-down during key-off) belong to the caller.
        """
        state = snapshot.model_state if isinstance(snapshot, CoreSnapshot) else snapshot
        if state is None:
            return
        temps = np.asarray(state.temps_K, dtype=np.float64)
        if temps.shape != (N_NODES,) or not np.all(np.isfinite(temps)):
            raise ValueError(f"a model state has {N_NODES} finite node temperatures")
        if self._state is None:
            self._restored = state
        else:
            self._state = state

    # ------------------------------------------------------------------ readers
    @property
    def model_state(self) -> State | None:
        return self._state

    @property
    def mode(self) -> ServiceMode:
        return self._verdict.mode if self._verdict is not None else ServiceMode.INIT

    def counters(self) -> dict[str, int]:
        """Every counter by dotted name, E2E verdicts included (``rx.EngineData.wrong_crc``)."""
        result = dict(self._count)
        for (message, status), n in self._decoder.counters.items():
            result[f"rx.{message}.{status.value}"] = n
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
            loop_lag_ns=self._lag_ns,
            model_running=self._state is not None,
            inputs=MappingProxyType(dict(v.inputs)) if v is not None else MappingProxyType({}),
            substituted=v.substituted if v is not None else (),
            counters=MappingProxyType(self.counters()),
        )


def drive_frames(
    core: ServiceCore, frames: Iterable[tuple[can.Message, int]], start_ns: int | None = None
) -> Iterator[tuple[int, list[can.Message]]]:
    """Feed time-ordered ``(frame, t_ns)`` to ``core`` with ticks on its period grid.

    Ticks fall at ``start_ns + k * period_ns`` (``start_ns`` defaults to the first frame's
    time); a frame at exactly a tick time is fed before that tick. Yields ``(tick_ns,
    output frames)`` for every tick up to the first grid time at or after the last frame.
    This is how replay and tests drive the core with frame timestamps.
    """
    period = core.period_ns
    next_ns = start_ns
    for msg, t_ns in frames:
        if next_ns is None:
            next_ns = t_ns
        while next_ns < t_ns:
            yield next_ns, core.tick(next_ns)
            next_ns += period
        core.on_frame(msg, t_ns)
    if next_ns is not None:
        yield next_ns, core.tick(next_ns)


def _si_limits(db: Database) -> dict[str, tuple[float, float]]:
    """The DBC's physical range of each input signal, in SI units."""
    limits: dict[str, tuple[float, float]] = {}
    wanted = {name for names in INPUT_SIGNALS.values() for name in names}
    for message_name in INPUT_MESSAGES:
        for signal in db.get_message_by_name(message_name).signals:
            lo = si_inputs({signal.name: signal.minimum})
            hi = si_inputs({signal.name: signal.maximum})
            for si_name, lo_value in lo.items():
                hi_value = hi[si_name]
                if si_name in wanted and _is_number(lo_value) and _is_number(hi_value):
                    limits[si_name] = (float(lo_value), float(hi_value))
    return limits


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _clamp_degc(temp_K: float, bounds: tuple[float, float]) -> float:
    return min(max(K_to_degc(temp_K), bounds[0]), bounds[1])
