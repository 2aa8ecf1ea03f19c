"""The service benchmark: the live daemon on python-can's virtual bus, in real time.

`vtms-ecu bench service [--json] [--duration S]` runs the unchanged :class:`Daemon` loop on
the monotonic clock in its own thread for ``S`` seconds (default 600), fed by the vehicle
simulator in another thread at the nominal input traffic (EngineData 50/s, VehicleData and
CoolantData 10/s each). In the second half a third thread adds 2000 frames/s of unrelated
IDs. Figures, each against its target:

- the daemon thread's CPU time per wall second (``time.thread_time``: the loop's own work,
  robust to the load of the machine; the senders' copies into the receive queue are theirs),
  with nominal traffic (<= 5 % of one core) and with the extra frames (<= 15 %);
- publish-period jitter: |interval between consecutive publish instants - 100 ms|, p99
  (<= 2 ms), and the deadline misses (0) over the whole run;
- the process's peak RSS (<= 100 MB);
- start-up to the first published frame of `vtms-ecu run` as a fresh process (< 2 s).

``--source`` picks the input traffic: ``contract`` (the above), ``j1939`` (the packaged J1939
map, :mod:`.j1939_sim` at its cycle times: EEC1 50/s, CCVS1 10/s, ET1, AMB, FD1 1/s) or
``obd2`` (the packaged OBD-II map polling :mod:`.obd_sim` over can-isotp at 5 Hz; the report
adds each PID's achieved sample rate).

The virtual bus filters by ID in Python where SocketCAN does it in the kernel, so the extra
frames cost more here than on a real bus. The machine is shared: the report carries the load
average; jitter depends on it, CPU time hardly.
"""

from __future__ import annotations

import itertools
import os
import resource
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

from vtms_ecu.benchmarking import Report

from .clock import MonotonicClock
from .lean import import_can_lean

if TYPE_CHECKING:
    pass

__all__ = ["run"]

DEFAULT_DURATION_S = 600.0
QUICK_DURATION_S = 20.0
EXTRA_FRAMES_PER_S = 2000
#: The extra frames go out in bursts every 10 ms (20 frames), as a busy bus delivers them.
EXTRA_BURST_PERIOD_S = 0.01
EXTRA_IDS = tuple(range(0x400, 0x500))
#: SCHED_FIFO priority of the loop thread when permitted (VTMS_BENCH_RT_PRIORITY=0: none).
RT_PRIORITY = int(os.environ.get("VTMS_BENCH_RT_PRIORITY", "10"))
TARGET_CPU_NOMINAL = 0.05
TARGET_CPU_EXTRA = 0.15
TARGET_JITTER_P99_MS = 2.0
TARGET_RSS_MB = 100.0
TARGET_STARTUP_S = 2.0
_NS = 1_000_000_000


def _percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    if not ordered:
        return float("nan")
    k = min(len(ordered) - 1, max(0, round(q * (len(ordered) - 1))))
    return ordered[k]


SOURCES = ("contract", "j1939", "obd2")


def _traffic(sim: object, channel: str, stop: threading.Event, flood: threading.Event) -> None:
    """The other ECUs of the bus, on absolute 10 ms deadlines: the vehicle's frames when
    due, 20 unrelated frames per slot once ``flood`` is set, and the frames others sent to
    this bus are read and dropped (a virtual bus queues everything for every member)."""
    import can

    from .daemon import set_realtime_priority

    # In the daemon's process the loop is the only thread. Here the other ECUs share its
    # GIL: at normal priority the OS would preempt them while they hold it (load of the
    # machine), and the loop would wait for the GIL, which it never does when deployed.
    if RT_PRIORITY > 1:
        set_realtime_priority(RT_PRIORITY - 1)
    per_burst = round(EXTRA_FRAMES_PER_S * EXTRA_BURST_PERIOD_S)
    extra = [can.Message(arbitration_id=i, is_extended_id=False, data=bytes(8)) for i in EXTRA_IDS]
    clock = MonotonicClock()
    period_ns = round(EXTRA_BURST_PERIOD_S * _NS)
    t0_ns = next_ns = clock.now_ns()
    k = 0
    with can.Bus(interface="virtual", channel=channel) as bus:
        while not stop.is_set():
            if sim is not None:
                frames = (
                    sim.frames_due(next_ns - t0_ns)  # type: ignore[attr-defined]
                    if hasattr(sim, "frames_due")
                    else sim.step(period_ns)  # type: ignore[attr-defined]
                )
                for frame in frames:
                    bus.send(frame)
            if flood.is_set():
                for _ in range(per_burst):
                    bus.send(extra[k % len(extra)])
                    k += 1
            while bus.recv(0.0) is not None:
                pass
            next_ns += period_ns
            clock.idle_until(next_ns, stop)


def startup_to_first_frame_s() -> float:
    """Wall time from spawning `vtms-ecu run` (virtual bus) to its `ready` log line.

    The loop logs `ready` right after the first tick's frames were sent.
    """
    env = dict(os.environ)
    src = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = src + os.pathsep + env.get("PYTHONPATH", "")
    env.pop("NOTIFY_SOCKET", None)
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        [sys.executable, "-m", "vtms_ecu.cli.main", "run", "--interface", "virtual",
         "--channel", "vtms-bench-startup", "--duration", "5"],
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )  # fmt: skip
    elapsed = float("nan")
    try:
        assert proc.stderr is not None
        for line in proc.stderr:
            if " ready " in line:
                elapsed = time.perf_counter() - t0
                break
    finally:
        proc.terminate()
        proc.communicate(timeout=10)
    return elapsed


def run(quick: bool, duration_s: float | None = None, source: str = "contract") -> Report:
    # The daemon's own start-up: python-can without its MF4 extras (see service/lean.py).
    import_can_lean()
    from vtms_ecu.canio.dbc import load_database
    from vtms_ecu.vehicle import load_vehicle

    from .core import ServiceCore
    from .daemon import BusLink, BusSpec, Daemon, open_bus, set_realtime_priority
    from .vehicle_sim import VehicleSim

    duration = duration_s or (QUICK_DURATION_S if quick else DEFAULT_DURATION_S)
    if source not in SOURCES:
        raise ValueError(f"source {source!r} is not one of {', '.join(SOURCES)}")
    from vtms_ecu.inputmap import load_input_map

    db = load_database()
    vehicle = load_vehicle()
    channel = f"vtms-bench-{os.getpid()}"
    inputs = load_input_map(
        None if source == "contract" else source,
        db,
        vehicle_max_torque_Nm=vehicle.engine.max_torque_Nm,
    )
    core = ServiceCore(db, vehicle, inputs=inputs)
    clock = MonotonicClock()
    spec = BusSpec("virtual", channel, can_filters=tuple(core.can_filters()))
    link = BusLink(lambda: open_bus(spec), clock, name=spec.describe())
    link.open()

    period_ns = core.period_ns
    starts: list[int] = []
    cpu_marks: dict[str, tuple[float, int]] = {}
    half_ns = round(duration / 2 * _NS)
    flood_go = threading.Event()
    t_begin = clock.now_ns()

    def on_tick(scheduled_ns: int, started_ns: int) -> None:
        starts.append(started_ns)
        now = clock.now_ns()
        if "begin" not in cpu_marks:
            cpu_marks["begin"] = (time.thread_time(), now)
        elif "half" not in cpu_marks and now - t_begin >= half_ns:
            cpu_marks["half"] = (time.thread_time(), now)
            flood_go.set()
        cpu_marks["end"] = (time.thread_time(), now)

    daemon = Daemon(core, link, clock, on_tick=on_tick)
    stop = threading.Event()
    ecu = ecu_bus = None
    sim: object = None
    if source == "contract":
        sim = VehicleSim(db, vehicle, "nedc", loop=True)
    elif source == "j1939":
        from .j1939_sim import J1939Engine

        sim = J1939Engine(rpm=1500.0, torque_pct=45.0, coolant_degC=85.0)
    else:
        import can

        from .obd_sim import ObdEcu

        ecu_bus = can.Bus(interface="virtual", channel=channel)
        ecu = ObdEcu(ecu_bus)
    traffic = threading.Thread(target=_traffic, args=(sim, channel, stop, flood_go), daemon=True)
    traffic.start()
    scheduling = ["other"]

    def run_daemon() -> None:
        # As deployed: the loop thread under SCHED_FIFO when the process may (systemd's
        # CPUSchedulingPolicy=fifo or `vtms-ecu run --rt-priority`); else as it is.
        if set_realtime_priority(RT_PRIORITY):
            scheduling[0] = f"fifo:{RT_PRIORITY}"
        daemon.run(stop, until_ns=t_begin + round(duration * _NS))

    daemon_thread = threading.Thread(target=run_daemon)
    daemon_thread.start()
    daemon_thread.join()
    stop.set()
    traffic.join(timeout=5)
    if ecu is not None:
        ecu.stop()
        ecu_bus.shutdown()  # type: ignore[union-attr]

    counters = daemon.all_counters()
    (c0, w0), (c1, w1), (c2, w2) = cpu_marks["begin"], cpu_marks["half"], cpu_marks["end"]
    cpu_nominal = (c1 - c0) / ((w1 - w0) / _NS)
    cpu_extra = (c2 - c1) / ((w2 - w1) / _NS)
    jitter_ms = [abs(b - a - period_ns) / 1e6 for a, b in itertools.pairwise(starts)]
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0

    report = Report("service")
    report.figures["source"] = source
    report.figures["duration_s"] = duration
    report.figures["load_average_1min"] = os.getloadavg()[0]
    report.figures["cpus"] = os.cpu_count()
    report.figures["daemon_scheduling"] = scheduling[0]
    report.figures["ticks"] = counters["tick.count"]
    report.figures["frames_used"] = counters["rx.used"]
    report.figures["frames_rejected"] = counters["rx.rejected"]
    report.figures["frames_sent"] = counters["bus.sent"]
    report.figures["jitter_median_ms"] = _percentile(jitter_ms, 0.5)
    report.figures["jitter_max_ms"] = max(jitter_ms, default=float("nan"))
    report.figures["loop_lag_max_ms"] = counters["loop.lag_max_ns"] / 1e6
    if source == "obd2":
        run_s = (w2 - w0) / _NS  # from the first tick to the last
        for key in sorted(k for k in counters if k.startswith("obd.pid.")):
            report.figures[f"{key}_per_s"] = counters[key] / run_s
        for key in ("obd.requests", "obd.missing", "obd.late", "obd.isotp_errors"):
            report.figures[key] = counters[key]
    report.check("cpu_nominal_fraction", cpu_nominal, "of one core", "<=", TARGET_CPU_NOMINAL)
    report.check("cpu_extra_2000fps_fraction", cpu_extra, "of one core", "<=", TARGET_CPU_EXTRA)
    report.check(
        "publish_jitter_p99_ms", _percentile(jitter_ms, 0.99), "ms", "<=", TARGET_JITTER_P99_MS
    )
    report.check("deadline_misses", counters["loop.deadline_missed"], "", "==", 0)
    report.check("rss_peak_MB", rss_mb, "MB", "<=", TARGET_RSS_MB)
    report.check("startup_to_first_frame_s", startup_to_first_frame_s(), "s", "<", TARGET_STARTUP_S)
    return report
