"""`vtms-ecu bench observer`: what the state correction buys, on simulated data with known truth.

The truth is the reference vehicle's network with perturbed parameters (wall heat, radiator,
capacities, convection; a fixed seed) driven through a WLTC with its hybrid engine-off phases,
a 10-minute soak with the engine and the mechanical pump standing, a motorway stretch and a
second soak. The estimator is the nominal model, run open loop and with the Kalman filter fed
by the truth's engine-out coolant plus sensor noise, rounded to the DBC's 0.1 K; then again
with a deliberately wrong model parameter (the wall heat 30 % low); the filter also without its
heat-input bias state. Figures: RMS and maximum errors of the valve-bridge and
stagnant-coolant temperatures, and the filter's cost per tick (with the vehicle file's parameter
uncertainty carried in its covariance, as the service runs it).
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from vtms_ecu.benchmarking import Report
from vtms_ecu.cycles import load_cycle
from vtms_ecu.model.driver import drive
from vtms_ecu.model.linalg import FloatArray
from vtms_ecu.model.network import Inputs, Model, State
from vtms_ecu.model.observer import Observer, ObserverParams
from vtms_ecu.model.params import ENGINE_OUTLET, HEAD_JACKET, VALVE_BRIDGE, ThermalParams
from vtms_ecu.model.uncertainty import Uncertainty
from vtms_ecu.vehicle import load_vehicle

AMBIENT_K = 283.15  # 10 degC: a cool day, a long warm-up
SENSOR_NOISE_K = 0.3
SENSOR_RESOLUTION_K = 0.1


def perturbed(params: ThermalParams, seed: int = 7) -> ThermalParams:
    """The 'real engine': the nominal parameters off by a few to ten per cent."""
    rng = np.random.default_rng(seed)
    capacity = tuple(
        c * f for c, f in zip(params.capacity_J_per_K, rng.uniform(0.92, 1.08, 12), strict=True)
    )
    convection = tuple(
        dataclasses.replace(link, ref_W_per_K=link.ref_W_per_K * float(rng.uniform(0.85, 1.15)))
        for link in params.convection
    )
    ambient = tuple(a * 1.2 for a in params.ambient_W_per_K)
    heat = dataclasses.replace(params.heat_input, scale=params.heat_input.scale * 1.12)
    radiator = dataclasses.replace(
        params.radiator, ua_air_ref_W_per_K=params.radiator.ua_air_ref_W_per_K * 0.9
    )
    return dataclasses.replace(
        params,
        capacity_J_per_K=capacity,
        convection=convection,
        ambient_W_per_K=ambient,
        heat_input=heat,
        radiator=radiator,
    )


def wrong_heat(params: ThermalParams, factor: float = 0.7) -> ThermalParams:
    """A deliberately wrong model: the wall heat from the maps `factor` of the true one."""
    return dataclasses.replace(
        params,
        heat_input=dataclasses.replace(params.heat_input, scale=params.heat_input.scale * factor),
    )


def scenario(quick: bool) -> list[Inputs]:
    """Per-step inputs (dt 0.1 s): WLTC, soak, motorway, soak; engine-off phases included."""
    vehicle = load_vehicle()
    dt = vehicle.dt_s
    t_cycle, v_cycle = load_cycle("wltc")
    if quick:
        keep = t_cycle <= 600.0
        t_cycle, v_cycle = t_cycle[keep], v_cycle[keep]
    soak_s = 200.0 if quick else 600.0
    motorway_s = 200.0 if quick else 600.0
    pieces_t = [t_cycle]
    pieces_v = [v_cycle]
    t_end = float(t_cycle[-1])
    for duration, speed in ((soak_s, 0.0), (motorway_s, 120.0 / 3.6), (soak_s, 0.0)):
        t = t_end + np.arange(1.0, duration + 1.0)
        v = np.full(len(t), speed)
        if speed > 0.0:  # a 30 s ramp up and down
            ramp = np.minimum(np.minimum(t - t_end, t[-1] - t + 1.0) / 30.0, 1.0)
            v = v * ramp
        pieces_t.append(t)
        pieces_v.append(v)
        t_end = float(t[-1])
    time_s = np.concatenate(pieces_t)
    speed = np.concatenate(pieces_v)
    d = drive(time_s, speed, vehicle.driveline)
    steps = round((time_s[-1] - time_s[0]) / dt)
    mid = time_s[0] + (np.arange(steps) + 0.5) * dt
    n = np.interp(mid, time_s, d.engine_speed_rad_s)
    bmep = np.interp(mid, time_s, d.bmep_Pa)
    vs = np.interp(mid, time_s, d.vehicle_speed_m_s)
    idx = np.clip(np.searchsorted(time_s, mid, side="right") - 1, 0, len(time_s) - 1)
    running = d.engine_running[idx]
    # A soak is a soak: the engine is off (the driver model idles a standing car's engine
    # until the hybrid logic stops it; here the key is off).
    soak = (vs < 0.01) & (mid > float(t_cycle[-1]))
    running = running & ~soak
    n = np.where(running, n, 0.0)
    bmep = np.where(running, bmep, 0.0)
    return [
        Inputs(float(a), float(b), float(c), AMBIENT_K, bool(r))
        for a, b, c, r in zip(n, bmep, vs, running, strict=True)
    ]


def _truth(model: Model, inputs: list[Inputs], dt: float) -> FloatArray:
    state = State.uniform(AMBIENT_K)
    out = np.empty((len(inputs), 12))
    for k, u in enumerate(inputs):
        state, _ = model.step(state, u, dt)
        out[k] = state.temps_K
    return out


def _estimate(
    model: Model,
    inputs: list[Inputs],
    dt: float,
    measured: FloatArray | None,
    params: ObserverParams | None = None,
    uncertainty: Uncertainty | None = None,
) -> tuple[FloatArray, float]:
    """Temperatures along the run (open loop if ``measured`` is None); seconds per step."""
    state = State.uniform(AMBIENT_K)
    out = np.empty((len(inputs), 12))
    observer = Observer(model, params, uncertainty) if measured is not None else None
    start = time.perf_counter()
    for k, u in enumerate(inputs):
        if observer is None:
            state, _ = model.step(state, u, dt)
        else:
            assert measured is not None
            state = observer.step(state, u, dt, float(measured[k])).state
        out[k] = state.temps_K
    return out, (time.perf_counter() - start) / len(inputs)


def _errors(est: FloatArray, truth: FloatArray, node: int, mask: np.ndarray) -> tuple[float, float]:
    e = est[mask, node] - truth[mask, node]
    return float(np.sqrt(np.mean(e * e))), float(np.max(np.abs(e)))


def run(quick: bool) -> Report:
    vehicle = load_vehicle()
    dt = vehicle.dt_s
    inputs = scenario(quick)
    truth = _truth(Model(perturbed(vehicle.thermal)), inputs, dt)
    rng = np.random.default_rng(11)
    noisy = truth[:, ENGINE_OUTLET] + rng.normal(0.0, SENSOR_NOISE_K, len(truth))
    measured = np.round(noisy / SENSOR_RESOLUTION_K) * SENSOR_RESOLUTION_K
    running = np.array([u.engine_running for u in inputs])
    # Judge after the first 300 s: both start from the same soaked state, the early warm-up
    # error is the model's, not the filter's.
    judged = np.arange(len(inputs)) * dt >= 300.0
    report = Report("observer")
    report.figures["duration_s"] = len(inputs) * dt
    report.figures["engine_off_share"] = float(np.mean(~running))
    results: dict[str, float] = {}
    cost = math.nan
    for label, params in (
        ("nominal", vehicle.thermal),
        ("wrong_heat", wrong_heat(vehicle.thermal)),
    ):
        model = Model(params)
        open_loop, _ = _estimate(model, inputs, dt, None)
        closed, per_step = _estimate(model, inputs, dt, measured, None, vehicle.uncertainty)
        no_bias, _ = _estimate(
            model, inputs, dt, measured, ObserverParams(estimate_heat_bias=False)
        )
        if label == "nominal":
            cost = per_step
        for node, name in ((VALVE_BRIDGE, "valve_bridge"), (HEAD_JACKET, "stagnant_coolant")):
            for how, est in (
                ("open_loop", open_loop),
                ("observer", closed),
                ("observer_no_heat_bias", no_bias),
            ):
                rms, worst = _errors(est, truth, node, judged)
                results[f"{label}_{name}_{how}_rms_K"] = rms
                results[f"{label}_{name}_{how}_max_K"] = worst
            soak_rms, _ = _errors(closed, truth, node, judged & ~running)
            results[f"{label}_{name}_observer_engine_off_rms_K"] = soak_rms
            soak_open, _ = _errors(open_loop, truth, node, judged & ~running)
            results[f"{label}_{name}_open_loop_engine_off_rms_K"] = soak_open
    report.figures.update(results)
    model_step = _model_step_cost(vehicle.thermal, inputs, dt)
    report.figures["model_step_us"] = model_step * 1e6
    report.check("observer_step_us", cost * 1e6, "us", "<=", 2000.0)  # 2 % of a 100 ms tick
    for label in ("nominal", "wrong_heat"):
        for name in ("valve_bridge", "stagnant_coolant"):
            ratio = (
                results[f"{label}_{name}_observer_rms_K"]
                / results[f"{label}_{name}_open_loop_rms_K"]
            )
            report.check(f"{label}_{name}_rms_ratio", ratio, "", "<", 1.0)
    return report


def _model_step_cost(params: ThermalParams, inputs: list[Inputs], dt: float) -> float:
    model = Model(params)
    state = State.uniform(AMBIENT_K)
    sample = inputs[: min(len(inputs), 5000)]
    start = time.perf_counter()
    for u in sample:
        state, _ = model.step(state, u, dt)
    return (time.perf_counter() - start) / len(sample)
