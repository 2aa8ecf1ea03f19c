"""The embedded demo: the vehicle simulator and the daemon in one process, on one clock.

Both sit on a python-can ``virtual`` channel of their own: the vehicle side (one bus) sends
the input frames and reads the virtual temperatures the daemon publishes; the daemon (its
own bus, the same kernel-style receive filters as in production) runs the unchanged
:class:`~vtms_ecu.service.daemon.Daemon` loop. The clock is a
:class:`~vtms_ecu.service.clock.FakeClock` on which the simulator's frames are scheduled
events; it is paced against the wall clock ``speed`` times faster than real time (``speed``
0: as fast as the machine goes). What the view shows is decoded from the frames on the bus.
"""

from __future__ import annotations

import itertools
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import can
from cantools.database import Database

from vtms_ecu.canio.dbc import OUTPUT_MESSAGES
from vtms_ecu.canio.faults import ServiceMode
from vtms_ecu.canio.units import K_to_degc
from vtms_ecu.vehicle import Vehicle

from .clock import FakeClock
from .core import ServiceCore
from .daemon import BusLink, BusSpec, Daemon, open_bus
from .outputs import OUTPUT_NODES
from .vehicle_sim import VehicleSim

__all__ = ["DemoSummary", "DemoView", "run_demo"]

_NS = 1_000_000_000
_channels = itertools.count()
_RAD_S_TO_RPM = 30.0 / math.pi
#: The wall clock is only consulted when the simulation is this far ahead of it [s].
_PACE_SLACK_S = 0.005
_SAMPLE_PERIOD_NS = _NS
#: The published temperatures by DBC signal name.
OUTPUT_TEMPS = tuple(signal for _node, signal in OUTPUT_NODES.values())


@dataclass(frozen=True)
class DemoView:
    """One update of the terminal view, decoded from the frames on the bus (degC)."""

    t_s: float
    vehicle_speed_kmh: float
    engine_speed_rpm: float
    engine_running: bool
    coolant_measured_degC: float
    temps_degC: dict[str, float]  # VirtualTemps signal -> value
    status: dict[str, int]  # VirtualTempStatus signal -> raw value
    frames_rx: int
    frames_tx: int


@dataclass
class DemoSummary:
    cycle: str
    simulated_s: float = 0.0
    wall_s: float = 0.0
    frames_in: int = 0
    frames_out: int = 0
    frames_rejected: int = 0
    deadline_misses: int = 0
    peak_degC: dict[str, float] = field(default_factory=dict)
    final_degC: dict[str, float] = field(default_factory=dict)
    coolant_measured_end_degC: float = float("nan")
    coolant_model_error_max_K: float = 0.0
    mode_share: dict[str, float] = field(default_factory=dict)
    counters: dict[str, int] = field(default_factory=dict)

    @property
    def acceleration(self) -> float:
        return self.simulated_s / self.wall_s if self.wall_s > 0 else float("inf")


class _Pacer:
    """Keeps simulated time at most ``speed`` times ahead of the wall clock."""

    def __init__(self, speed: float) -> None:
        self.speed = speed
        self.wall0 = time.perf_counter()

    def __call__(self, t_from_ns: int, t_to_ns: int) -> None:
        if self.speed <= 0:
            return
        ahead_s = t_to_ns / _NS / self.speed - (time.perf_counter() - self.wall0)
        if ahead_s > _PACE_SLACK_S:
            time.sleep(ahead_s)


def run_demo(
    db: Database,
    vehicle: Vehicle,
    *,
    cycle: str = "nedc",
    ambient_K: float = 293.15,
    speed: float = 60.0,
    duration_s: float | None = None,
    view_every_s: float = 1.0,
    on_view: Callable[[DemoView], None] | None = None,
    stop: threading.Event | None = None,
    on_output: Callable[[int, bytes, int], None] | None = None,
    channel: str | None = None,
) -> DemoSummary:
    """Drive ``cycle`` through the daemon on a virtual bus; returns the summary.

    ``on_view`` is called every ``view_every_s`` simulated seconds with what is on the bus;
    ``on_output(frame_id, data, t_ns)`` with every frame the daemon published, as received on
    the vehicle's side (simulated time). ``channel``: the virtual channel (default: a new one).
    """
    channel = channel or f"vtms-demo-{next(_channels)}"
    clock = FakeClock(on_advance=_Pacer(speed))
    stop = stop or threading.Event()
    sim = VehicleSim(db, vehicle, cycle, ambient_K, loop=False)
    end_ns = round((sim.duration_s if duration_s is None else duration_s) * _NS)
    core = ServiceCore(db, vehicle)
    spec = BusSpec("virtual", channel, can_filters=tuple(core.can_filters()))
    link = BusLink(lambda: open_bus(spec), clock, name=spec.describe())
    link.open()
    vehicle_bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    output_ids = {db.get_message_by_name(n).frame_id: n for n in OUTPUT_MESSAGES}
    latest: dict[str, dict[str, float]] = {}
    summary = DemoSummary(cycle=cycle)
    modes = dict.fromkeys(ServiceMode, 0)

    def send_inputs() -> None:
        now = clock.now_ns()
        for frame in sim.frames_due(now):
            vehicle_bus.send(frame)
        if sim.next_ns() <= end_ns:
            clock.call_at(sim.next_ns(), send_inputs)

    raw: dict[str, can.Message] = {}

    def drain_outputs() -> None:
        while (msg := vehicle_bus.recv(0.0)) is not None:
            name = output_ids.get(msg.arbitration_id)
            if name is not None:
                raw[name] = msg
            if on_output is not None:
                on_output(msg.arbitration_id, bytes(msg.data), clock.now_ns())

    def decoded(name: str) -> dict[str, float] | None:
        msg = raw.get(name)
        if msg is None:
            return None
        values = db.decode_message(msg.arbitration_id, msg.data, decode_choices=False)
        latest[name] = values
        return values

    next_view_ns = [0]
    next_sample_ns = [0]

    def after_tick(core_: ServiceCore, t_ns: int) -> None:
        drain_outputs()
        modes[core_.mode] += 1
        view_due = on_view is not None and t_ns >= next_view_ns[0]
        # Peaks and the model-vs-sensor error from the bus once per simulated second (and
        # for each view): decoding every frame would cost more than the daemon itself.
        if not view_due and t_ns < next_sample_ns[0]:
            return
        next_sample_ns[0] = t_ns + _SAMPLE_PERIOD_NS
        temps = decoded("VirtualTemps")
        if temps is None:
            return
        measured = K_to_degc(sim.temp_coolant_K)
        if core_.model_state is not None:  # not the cold-start estimate published in INIT
            for name in OUTPUT_TEMPS:
                summary.peak_degC[name] = max(summary.peak_degC.get(name, -1e9), temps[name])
            error = abs(temps["CoolantTempEngineOutModel"] - measured)
            summary.coolant_model_error_max_K = max(summary.coolant_model_error_max_K, error)
        if view_due:
            next_view_ns[0] = t_ns + round(view_every_s * _NS)
            point = sim.point
            counters = core_.counters()
            on_view(
                DemoView(
                    t_s=t_ns / _NS,
                    vehicle_speed_kmh=float(point.get("vehicle_speed_m_s", 0.0)) * 3.6,
                    engine_speed_rpm=float(point.get("engine_speed_rad_s", 0.0)) * _RAD_S_TO_RPM,
                    engine_running=bool(point.get("engine_running", False)),
                    coolant_measured_degC=measured,
                    temps_degC={name: float(temps[name]) for name in OUTPUT_TEMPS},
                    status={
                        k: int(v)
                        for k, v in (decoded("VirtualTempStatus") or {}).items()
                        if "_" not in k
                    },
                    frames_rx=counters["rx.used"],
                    frames_tx=sum(counters[f"tx.{name}"] for name in OUTPUT_MESSAGES),
                )
            )

    daemon = Daemon(core, link, clock)
    daemon.add_tick_hook(after_tick)
    clock.call_at(0, send_inputs)
    wall0 = time.perf_counter()
    try:
        daemon.run(stop, until_ns=end_ns + core.period_ns)
    finally:
        vehicle_bus.shutdown()
    summary.wall_s = time.perf_counter() - wall0
    summary.simulated_s = min(clock.now_ns(), end_ns) / _NS
    counters = daemon.all_counters()
    summary.counters = counters
    summary.frames_in = counters["rx.total"]
    summary.frames_out = counters["bus.sent"]
    summary.frames_rejected = counters["rx.rejected"]
    summary.deadline_misses = counters["loop.deadline_missed"]
    final = decoded("VirtualTemps") or {}
    summary.final_degC = {name: float(final[name]) for name in OUTPUT_TEMPS if name in final}
    summary.coolant_measured_end_degC = K_to_degc(sim.temp_coolant_K)
    total = sum(modes.values()) or 1
    summary.mode_share = {mode.name.lower(): n / total for mode, n in modes.items()}
    return summary
