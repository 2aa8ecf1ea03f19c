"""The plant benchmark: one WLTC (1800 s) at dt = 0.1 s through the test plant.

`vtms-ecu bench plant` runs it: median of three runs of ``run_route`` (driver model, 18 000
implicit steps, sensors, tables), wall and CPU time, against the target of a few seconds so
that tests and measurement loops can afford it; the energy-balance residual of the run beside
it. The machine is shared: the report carries the 1-minute load average.
"""

from __future__ import annotations

import os
import statistics
import time

from vtms_ecu.benchmarking import Report
from vtms_ecu.vehicle import load_vehicle

from .routes import ROUTES
from .run import run_route

TARGET_WLTC_CPU_S = 5.0
RUNS = 3


def run(quick: bool = False) -> Report:
    vehicle = load_vehicle()
    route = ROUTES["wltc"](10.0)
    if quick:
        import dataclasses

        route = dataclasses.replace(route, speed_kmh=route.speed_kmh[:300])
    wall, cpu = [], []
    residual = throughput = 0.0
    for _ in range(1 if quick else RUNS):
        w0, c0 = time.perf_counter(), time.process_time()
        result = run_route(vehicle, route, dt_s=0.1)
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
        residual = result.trace.energy_residual_J
        throughput = sum(abs(v) for v in result.trace.energy_J.values())
    report = Report("plant")
    report.figures["route"] = f"{route.label}, {route.speed_kmh.size - 1} s at dt 0.1 s"
    report.figures["wall_s_median"] = statistics.median(wall)
    report.figures["energy_residual_J"] = residual
    report.figures["energy_throughput_J"] = throughput
    report.figures["load_average_1min"] = os.getloadavg()[0]
    report.check("cpu_s_median", statistics.median(cpu), "s", "<=", TARGET_WLTC_CPU_S)
    return report
