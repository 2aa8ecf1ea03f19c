"""The model benchmark: the cost of one model step and of a whole offline cycle.

`vtms-ecu bench [model] [--json]` runs it. Two figures, each against its target:

- the model step time, median and 99th percentile of single `Model.step` calls timed one by
  one over at least 100 000 steps of the reference vehicle at its dt, driven by realistic and
  varying inputs: cold-start NEDC laps back to back with the driver model's operating points,
  the hybrid's engine-off phases and fuel cut-off, the thermostat opening and regulating, and
  the ambient temperature changing from lap to lap (so neither the state nor the inputs are
  frozen); from it the real-time factor dt / median step;
- the share of those steps that reused the previous step's propagator (bit-identical
  results; engine off, or a steady operating point with the thermostat still);
- the time to simulate one cold NEDC at dt = 0.1 s with `simulate` (the offline path: input
  sampling, every step, recording of every channel), median of three runs.

The machine is shared: the report carries the 1-minute load average next to the figures.
"""

from __future__ import annotations

import math
import os
import time

import numpy as np

from vtms_ecu.benchmarking import Report
from vtms_ecu.model.network import Inputs, Model, State
from vtms_ecu.model.simulate import Trace, simulate
from vtms_ecu.offline import ZERO_DEGC_K, cycle_trace
from vtms_ecu.vehicle import Vehicle, load_vehicle

STEPS = 100_000
QUICK_STEPS = 2_000
NEDC_DT_S = 0.1
NEDC_RUNS = 3
TARGET_STEP_MEDIAN_US = 30.0
TARGET_NEDC_S = 1.0
# Ambient of the successive laps [degC]: the first lap starts cold at the first of them.
LAP_AMBIENTS_DEGC = (20.0, -7.0, 35.0, 5.0, 25.0, -20.0, 15.0, 40.0, 0.0)


def lap_inputs(trace: Trace, dt_s: float, ambient_K: float) -> list[Inputs]:
    """The step inputs of one lap of `trace`, sampled at mid-step as `simulate` does."""
    t0, t_end = float(trace.time_s[0]), float(trace.time_s[-1])
    steps = max(1, round((t_end - t0) / dt_s))
    mid = t0 + (np.arange(steps) + 0.5) * dt_s
    speed = np.interp(mid, trace.time_s, trace.engine_speed_rad_s).tolist()
    bmep = np.interp(mid, trace.time_s, trace.bmep_Pa).tolist()
    vspeed = np.interp(mid, trace.time_s, trace.vehicle_speed_m_s).tolist()
    last = np.clip(np.searchsorted(trace.time_s, mid, side="right") - 1, 0, len(trace.time_s) - 1)
    running = np.asarray(trace.engine_running, dtype=bool)[last].tolist()
    return [Inputs(speed[k], bmep[k], vspeed[k], ambient_K, running[k]) for k in range(steps)]


def step_inputs(vehicle: Vehicle, dt_s: float, steps: int) -> list[Inputs]:
    """`steps` inputs: NEDC laps back to back, each at the next ambient of the list."""
    trace = cycle_trace(vehicle, "nedc", ZERO_DEGC_K + LAP_AMBIENTS_DEGC[0])
    out: list[Inputs] = []
    lap = 0
    while len(out) < steps:
        ambient_K = ZERO_DEGC_K + LAP_AMBIENTS_DEGC[lap % len(LAP_AMBIENTS_DEGC)]
        out += lap_inputs(trace, dt_s, ambient_K)
        lap += 1
    return out[:steps]


def time_steps(
    model: Model, state: State, inputs: list[Inputs], dt_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Wall time of each step [ns], the state carried from step to step, and whether each
    step built its propagator (True) or reused the last one."""
    times = np.empty(len(inputs), dtype=np.int64)
    rebuilt = np.empty(len(inputs), dtype=bool)
    clock = time.perf_counter_ns
    step = model.step
    before = model.propagator_rebuilds
    for k, u in enumerate(inputs):
        t0 = clock()
        state, _ = step(state, u, dt_s)
        times[k] = clock() - t0
        after = model.propagator_rebuilds
        rebuilt[k] = after != before
        before = after
    return times, rebuilt


def timer_overhead_ns(samples: int = 20_000) -> float:
    """Median cost of the two clock reads around an empty body [ns] (included in the steps)."""
    clock = time.perf_counter_ns
    times = np.empty(samples, dtype=np.int64)
    for k in range(samples):
        t0 = clock()
        times[k] = clock() - t0
    return float(np.median(times))


def time_nedc(vehicle: Vehicle, runs: int) -> tuple[float, int]:
    """Median wall time of `simulate` over a cold NEDC at 20 degC and dt 0.1 s [s], and steps."""
    ambient_K = ZERO_DEGC_K + 20.0
    trace = cycle_trace(vehicle, "nedc", ambient_K)
    model = Model(vehicle.thermal)
    walls = []
    steps = 0
    for _ in range(runs):
        t0 = time.perf_counter()
        result = simulate(model, trace, NEDC_DT_S, State.uniform(ambient_K))
        walls.append(time.perf_counter() - t0)
        steps = len(result.time_s) - 1
    return float(np.median(walls)), steps


def run(quick: bool) -> Report:
    vehicle = load_vehicle()
    dt_s = vehicle.dt_s
    model = Model(vehicle.thermal)
    n = QUICK_STEPS if quick else STEPS
    inputs = step_inputs(vehicle, dt_s, n)
    start = State.uniform(ZERO_DEGC_K + LAP_AMBIENTS_DEGC[0])
    time_steps(model, start, inputs[: min(n, 2_000)], dt_s)  # warm caches and allocators
    times_ns, rebuilt = time_steps(model, start, inputs, dt_s)
    times_us = times_ns / 1e3
    median_us = float(np.median(times_us))
    p99_us = float(np.percentile(times_us, 99.0))
    nedc_s, nedc_steps = time_nedc(vehicle, 1 if quick else NEDC_RUNS)

    report = Report("model")
    report.figures["vehicle"] = vehicle.id
    report.figures["steps"] = n
    report.figures["dt_s"] = dt_s
    report.figures["engine_running_share"] = float(np.mean([u.engine_running for u in inputs]))
    report.check("model_step_median_us", median_us, "us", "<=", TARGET_STEP_MEDIAN_US)
    report.figures["model_step_p99_us"] = p99_us
    report.figures["model_step_mean_us"] = float(times_us.mean())
    running = np.array([u.engine_running for u in inputs])
    for name, mask in (
        ("engine_running", running),
        ("engine_off", ~running),
        ("rebuild", rebuilt),
        ("reuse", ~rebuilt),
    ):
        if mask.any():
            report.figures[f"model_step_median_{name}_us"] = float(np.median(times_us[mask]))
    # Steps that reused the last propagator (same conductances and dt; the result is the same).
    report.figures["propagator_reuse_share"] = float(np.mean(~rebuilt))
    report.figures["timer_overhead_us"] = timer_overhead_ns() / 1e3
    report.figures["real_time_factor"] = dt_s / (median_us * 1e-6) if median_us > 0 else math.inf
    report.check("nedc_simulation_s", nedc_s, "s", "<=", TARGET_NEDC_S)
    report.figures["nedc_steps"] = nedc_steps
    report.figures["load_average_1min"] = os.getloadavg()[0]
    report.figures["quick"] = quick
    return report
