"""A long run as a controller lives it, accelerated: drives, key-offs, bus-offs, restarts.

One :class:`~vtms_ecu.service.clock.FakeClock` carries the whole run; the daemon loop
(:class:`~vtms_ecu.service.daemon.Daemon`, unchanged) runs on a python-can ``virtual``
channel with its state file, fed by the vehicle simulator. A seeded schedule alternates
drives (a looping legal cycle) and key-offs (the controller is off: a clean stop with its
final save, the clock jumps, the plant cools by the exact cool-down, the next key-on is a new
process that warm-starts from the file). Within a drive, at random moments: bus-offs (the
daemon's bus closed under it; the link reopens with back-off) and crashes (the process gone
without a final save, back after a restart gap, as ``Restart=on-failure`` does).

Checked all along, each failure counted: the output frames' E2E (a new sender or a bus
outage may lose frames, never repeat or corrupt them); every state file written loads, with
a sequence number that only grows; no encode error (an out-of-range LoopLag or FaultFlags
would be one); a qualifier Valid only in NORMAL without a fault and with the published value
within 3 sigma + 1 K of the plant's. Sampled once per simulated hour: the process's resident
memory, the number of live Python objects and the loop's wall time per tick.
"""

from __future__ import annotations

import gc
import itertools
import logging
import os
import random
import statistics
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import can
from cantools.database import Database

from vtms_ecu.benchmarking import Report
from vtms_ecu.canio.dbc import e2e_data_id
from vtms_ecu.canio.e2e import E2EChecker, E2EStatus
from vtms_ecu.canio.faults import FaultFlag, Qualifier, ServiceMode
from vtms_ecu.model.cooldown import CoolDown
from vtms_ecu.model.network import Model
from vtms_ecu.model.params import ENGINE_OUTLET, HEAD_JACKET, VALVE_BRIDGE
from vtms_ecu.persistence.store import read_state
from vtms_ecu.vehicle import Vehicle

from .clock import FakeClock
from .core import ServiceCore
from .daemon import BusLink, BusSpec, Daemon, open_bus
from .persist import CorePersistence
from .vehicle_sim import VehicleSim

__all__ = ["HourSample", "SoakResult", "make_schedule", "run", "run_soak"]

_NS = 1_000_000_000
_HOUR_NS = 3600 * _NS
_channels = itertools.count()
_PAGE = os.sysconf("SC_PAGE_SIZE")
AMBIENT_K = 288.15
_CYCLES = ("wltc", "nedc")
#: Published signal, plant node and qualifier index of each qualified output.
_OUTPUTS = (
    ("StagnantCoolantTemp", HEAD_JACKET, 0),
    ("ValveBridgeTemp", VALVE_BRIDGE, 1),
    ("CoolantTempEngineOutModel", ENGINE_OUTLET, 2),
)
_QUALS = ("StagnantCoolantTempQual", "ValveBridgeTempQual", "CoolantTempEngineOutModelQual")


@dataclass(frozen=True)
class Drive:
    duration_s: float
    cycle: str
    crashes_at_s: tuple[float, ...] = ()  # into the drive
    bus_offs_at_s: tuple[float, ...] = ()


@dataclass(frozen=True)
class KeyOff:
    duration_s: float


def make_schedule(
    hours: float,
    seed: int,
    *,
    drive_s: tuple[float, float] = (900.0, 3600.0),
    off_s: tuple[float, float] = (600.0, 3600.0),
    events_per_hour: float = 2.0,
) -> list[Drive | KeyOff]:
    """Drives and key-offs filling ``hours`` of clock time; crashes and bus-offs at random
    moments of the drives, ``events_per_hour`` of each on average."""
    rng = random.Random(seed)
    out: list[Drive | KeyOff] = []
    t = 0.0
    end = hours * 3600.0
    while t < end:
        d = min(rng.uniform(*drive_s), end - t)
        n_crash = _poisson(rng, events_per_hour * d / 3600.0)
        n_off = _poisson(rng, events_per_hour * d / 3600.0)
        crashes = tuple(sorted(rng.uniform(60.0, max(d - 60.0, 61.0)) for _ in range(n_crash)))
        bus_offs = tuple(sorted(rng.uniform(30.0, max(d - 30.0, 31.0)) for _ in range(n_off)))
        out.append(Drive(d, rng.choice(_CYCLES), crashes, bus_offs))
        t += d
        if t < end:
            off = min(rng.uniform(*off_s), end - t)
            out.append(KeyOff(off))
            t += off
    return out


def _poisson(rng: random.Random, mean: float) -> int:
    n, p, limit = 0, 1.0, pow(2.718281828459045, -mean)
    while True:
        p *= rng.random()
        if p <= limit:
            return n
        n += 1


@dataclass(frozen=True)
class HourSample:
    """The run at the end of one simulated hour (clock time, key-offs included)."""

    hour: float  # clock time of the sample [h]
    rss_MB: float
    live_objects: int
    tick_median_us: float  # the loop's wall time per tick over that hour (ticks of it)
    tick_p99_us: float
    ticks: int


@dataclass
class SoakResult:
    hours: list[HourSample] = field(default_factory=list)
    simulated_s: float = 0.0
    wall_s: float = 0.0
    ticks: int = 0
    drives: int = 0
    key_offs: int = 0
    crashes: int = 0
    bus_offs: int = 0
    saves: int = 0
    last_sequence: int = 0
    failures: dict[str, int] = field(default_factory=dict)
    examples: dict[str, str] = field(default_factory=dict)
    valid_share: float = 0.0

    def fail(self, cause: str, detail: str) -> None:
        self.failures[cause] = self.failures.get(cause, 0) + 1
        self.examples.setdefault(cause, detail)


class _Process:
    """One life of the daemon: core, bus, loop and state file, until a stop or a crash."""

    def __init__(self, run: _Soak) -> None:
        self.run = run
        self.core = ServiceCore(run.db, run.vehicle)
        spec = BusSpec("virtual", run.channel, can_filters=tuple(self.core.can_filters()))
        self.link = BusLink(lambda: open_bus(spec), run.clock, name=spec.describe())
        self.link.open()
        self.persist = CorePersistence(
            self.core, run.path, wall_ns=run.wall_ns, background=False, save_period_s=10.0
        )
        self.persist.load()
        self.daemon = Daemon(self.core, self.link, run.clock, on_tick=run.on_tick)
        self.daemon.add_tick_hook(self._after_tick)
        self._saves = 0

    def _after_tick(self, core: ServiceCore, t_ns: int) -> None:
        self.persist.after_tick(t_ns)
        saves = self.persist.store.counters.saves
        if saves != self._saves:
            self._saves = saves
            self.run.check_file()
        self.run.check_published(core)

    def live(self, until_ns: int) -> None:
        self.daemon.run(threading.Event(), until_ns=until_ns)

    def crash(self) -> None:
        """Gone without a final save (SIGKILL, a fault): only the bus is freed."""
        self.link.close()

    def stop(self) -> None:
        """The clean stop at key-off: the final state, written."""
        self.persist.close()
        self.link.close()


class _Soak:
    def __init__(
        self, db: Database, vehicle: Vehicle, workdir: Path, seed: int, sample_s: float
    ) -> None:
        self.db, self.vehicle = db, vehicle
        self.rng = random.Random(seed + 1)
        self.clock = FakeClock()
        self.wall0_ns = 1_765_000_000 * _NS
        self.path = workdir / "state.json"
        self.channel = f"vtms-soak-{next(_channels)}"
        self.bus = can.Bus(interface="virtual", channel=self.channel, preserve_timestamps=True)
        self.result = SoakResult()
        self.cooldown = CoolDown(Model(vehicle.thermal))
        self.plant = None
        self.sim: VehicleSim | None = None
        self.drive0_ns = 0
        self._checkers = {
            msg.frame_id: E2EChecker(e2e_data_id(msg), msg.length)
            for msg in (db.get_message_by_name(n) for n in ("VirtualTemps", "VirtualTempStatus"))
        }
        self._ids = {db.get_message_by_name(n).frame_id: n for n in self._checkers_names()}
        self._latest: dict[str, can.Message] = {}
        self._last_tick_wall = 0.0
        self._tick_us: list[float] = []
        self._valid = 0
        self._published = 0
        self._sample_ns = round(sample_s * _NS)
        self._next_sample_ns = self._sample_ns

    def _checkers_names(self) -> tuple[str, ...]:
        return ("VirtualTemps", "VirtualTempStatus")

    def wall_ns(self) -> int:
        return self.wall0_ns + self.clock.now_ns()

    # -- the loop's figures ----------------------------------------------------------------
    def on_tick(self, scheduled_ns: int, started_ns: int) -> None:
        now = time.perf_counter()
        if self._last_tick_wall:
            self._tick_us.append((now - self._last_tick_wall) * 1e6)
        self._last_tick_wall = now
        self.result.ticks += 1
        if scheduled_ns >= self._next_sample_ns:
            self._sample()

    def _sample(self) -> None:
        gc.collect()
        ticks = sorted(self._tick_us) or [0.0]
        self.result.hours.append(
            HourSample(
                self._next_sample_ns / _HOUR_NS,
                _rss_MB(),
                len(gc.get_objects()),
                statistics.median(ticks),
                ticks[min(len(ticks) - 1, round(0.99 * (len(ticks) - 1)))],
                len(self._tick_us),
            )
        )
        self._tick_us = []
        self._next_sample_ns += self._sample_ns

    # -- checks ----------------------------------------------------------------------------
    def resync(self) -> None:
        """A new sender or a bus outage: the consumer's E2E state starts again."""
        for checker in self._checkers.values():
            checker.reset()
        self._latest.clear()

    def check_file(self) -> None:
        d = read_state(
            self.path,
            vehicle_id=self.vehicle.id,
            vehicle_digest=self.vehicle.digest,
            now_wall_ns=self.wall_ns(),
        )
        r = self.result
        r.saves += 1
        if d.stored is None or not d.status.usable:
            r.fail("state_file_unloadable", d.reason)
            return
        seq = d.stored.sequence
        if seq <= r.last_sequence or seq >= 1 << 63:
            r.fail("sequence_not_growing", f"{r.last_sequence} -> {seq}")
        r.last_sequence = seq

    def check_published(self, core: ServiceCore) -> None:
        while (msg := self.bus.recv(0.0)) is not None:
            checker = self._checkers.get(msg.arbitration_id)
            if checker is None:
                continue
            status = checker.check(msg.data)
            if not status.usable:
                self.result.fail(f"e2e_{status.value}", f"id 0x{msg.arbitration_id:x}")
                checker.reset()
            elif status is not E2EStatus.OK and status is not E2EStatus.INITIAL:
                self.result.fail(f"e2e_{status.value}", f"id 0x{msg.arbitration_id:x}")
            self._latest[self._ids[msg.arbitration_id]] = msg
        if len(self._latest) < 2 or self.sim is None:
            return
        temps_msg, status_msg = self._latest["VirtualTemps"], self._latest["VirtualTempStatus"]
        self._latest.clear()
        status = self.db.decode_message(
            status_msg.arbitration_id, status_msg.data, decode_choices=False
        )
        self._published += 1
        quals = [int(status[q]) for q in _QUALS]
        if Qualifier.VALID not in quals:
            return
        self._valid += 1
        mode, faults = ServiceMode(int(status["ServiceMode"])), FaultFlag(int(status["FaultFlags"]))
        if mode is not ServiceMode.NORMAL or faults:
            self.result.fail("valid_while_faulty", f"mode {mode.name} faults 0x{int(faults):04x}")
        temps = self.db.decode_message(temps_msg.arbitration_id, temps_msg.data)
        sigma = core.output_sigma
        truth = self.sim.plant_state.temps_K
        for (signal, node, i), q in zip(_OUTPUTS, quals, strict=True):
            if q != Qualifier.VALID or sigma is None:
                continue
            s = (sigma.stagnant_coolant, sigma.valve_bridge, sigma.coolant_engine_out_model)[i]
            error = abs(float(temps[signal]) + 273.15 - float(truth[node]))
            if error > 3.0 * s + 1.0:
                self.result.fail(
                    "valid_beyond_3_sigma",
                    f"{signal} {error:.1f} K, sigma {s:.1f} at {self.clock.now_ns() / _NS:.0f} s",
                )

    # -- the schedule ----------------------------------------------------------------------
    def send_inputs(self) -> None:
        sim = self.sim
        if sim is None:
            return
        now = self.clock.now_ns()
        for frame in sim.frames_due(now - self.drive0_ns):
            self.bus.send(frame)
        self.clock.call_at(self.drive0_ns + sim.next_ns(), self._sender(sim))

    def _sender(self, sim: VehicleSim) -> Callable[[], None]:
        return lambda: self.send_inputs() if self.sim is sim else None

    def drive(self, d: Drive) -> None:
        r = self.result
        r.drives += 1
        sim = VehicleSim(self.db, self.vehicle, d.cycle, AMBIENT_K, loop=True)
        if self.plant is not None:
            sim.plant_state = self.plant
        self.sim, self.drive0_ns = sim, self.clock.now_ns()
        self.clock.call_at(self.drive0_ns, self._sender(sim))
        end_ns = self.drive0_ns + round(d.duration_s * _NS)
        for t_s in d.bus_offs_at_s:
            self.clock.call_at(self.drive0_ns + round(t_s * _NS), self._bus_off)
        crashes = [self.drive0_ns + round(t * _NS) for t in d.crashes_at_s]
        for boundary in [*crashes, end_ns]:
            self.resync()
            self.process = _Process(self)
            self.process.live(boundary)
            if boundary == end_ns:
                self.process.stop()
                self.check_file()  # the final save at key-off
            else:
                r.crashes += 1
                self.process.crash()
                gap_ns = round(self.rng.uniform(0.5, 3.0) * _NS)  # RestartSec + start-up
                while self.clock.now_ns() < boundary + gap_ns:
                    self.clock.idle_until(boundary + gap_ns)  # the vehicle sends on; nobody hears
        self.plant = sim.plant_state
        self.sim = None

    def _bus_off(self) -> None:
        link = self.process.link
        if link.bus is not None:
            self.result.bus_offs += 1
            link.bus.shutdown()  # the next receive fails: the link closes and reopens
            self.resync()

    def key_off(self, k: KeyOff) -> None:
        self.result.key_offs += 1
        assert self.plant is not None
        self.plant = self.cooldown.propagate(self.plant, k.duration_s, AMBIENT_K)
        self.clock.advance(round(k.duration_s * _NS))  # the controller is off: no ticks


def run_soak(
    db: Database,
    vehicle: Vehicle,
    hours: float,
    workdir: Path,
    *,
    seed: int = 1,
    schedule: list[Drive | KeyOff] | None = None,
    sample_s: float = 3600.0,
) -> SoakResult:
    """Run the schedule (default: `make_schedule(hours, seed)`), sampling memory and tick
    time every ``sample_s`` of clock time; see the module doc."""
    soak = _Soak(db, vehicle, workdir, seed, sample_s)
    plan = schedule if schedule is not None else make_schedule(hours, seed)
    quiet = logging.getLogger("vtms_ecu")
    level = quiet.level
    quiet.setLevel(logging.ERROR)  # thousands of starts and bus-offs: their lines, not here
    wall0 = time.perf_counter()
    try:
        for item in plan:
            if isinstance(item, Drive):
                soak.drive(item)
            else:
                soak.key_off(item)
        if soak._next_sample_ns <= soak.clock.now_ns() + _NS:
            soak._sample()
    finally:
        quiet.setLevel(level)
        soak.bus.shutdown()
    r = soak.result
    r.wall_s = time.perf_counter() - wall0
    r.simulated_s = soak.clock.now_ns() / _NS
    r.valid_share = soak._valid / soak._published if soak._published else 0.0
    return r


def _rss_MB() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * _PAGE / 1e6


#: Targets of `vtms-ecu bench soak`: the last hour against the first.
TARGET_RSS_GROWTH_MB = 5.0
TARGET_OBJECT_GROWTH = 0.01  # relative
TARGET_TICK_RATIO = 1.25  # median wall time per tick; the machine is shared


def run(quick: bool, hours: float | None = None, duration_s: float | None = None) -> Report:
    """`vtms-ecu bench soak [--hours H]` (default 24, --quick 2): see the module doc."""
    import tempfile

    from vtms_ecu.canio.dbc import load_database
    from vtms_ecu.vehicle import load_vehicle

    h = hours if hours is not None else (2.0 if quick else 24.0)
    with tempfile.TemporaryDirectory() as tmp:
        r = run_soak(load_database(), load_vehicle(), h, Path(tmp), seed=1)
    report = Report("soak")
    f = report.figures
    f.update(
        simulated_h=r.simulated_s / 3600.0,
        wall_s=r.wall_s,
        ticks=r.ticks,
        drives=r.drives,
        key_offs=r.key_offs,
        crashes=r.crashes,
        bus_offs=r.bus_offs,
        saves=r.saves,
        last_sequence=r.last_sequence,
        valid_share=r.valid_share,
        load_avg_1min=os.getloadavg()[0],
    )
    for sample in r.hours:
        f[f"hour_{sample.hour:g}"] = (
            f"rss {sample.rss_MB:.1f} MB, {sample.live_objects} objects, tick median "
            f"{sample.tick_median_us:.0f} us p99 {sample.tick_p99_us:.0f} us ({sample.ticks})"
        )
    for cause, example in r.examples.items():
        f[f"failure_{cause}"] = f"{r.failures[cause]}x, e.g. {example}"
    report.check("failures", sum(r.failures.values()), "", "==", 0)
    report.check("saves_loaded", r.saves, "files", ">", 0)
    if len(r.hours) >= 2:
        a, b = r.hours[0], r.hours[-1]
        report.check("rss_growth", b.rss_MB - a.rss_MB, "MB", "<=", TARGET_RSS_GROWTH_MB)
        report.check(
            "live_object_growth",
            (b.live_objects - a.live_objects) / a.live_objects,
            "",
            "<=",
            TARGET_OBJECT_GROWTH,
        )
        report.check(
            "tick_time_ratio", b.tick_median_us / a.tick_median_us, "", "<=", TARGET_TICK_RATIO
        )
    return report
