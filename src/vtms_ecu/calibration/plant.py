"""A higher-fidelity reference plant that produces "measured" recordings with known truth.

It exists to prove the calibration loop: a plant whose physics differ from the model's in
known ways, so that a calibration must find them. Compared with the model it has

- parameters away from the vehicle file's (heat input, heat transfer, mass split, radiator,
  thermostat), which the base calibration must recover;
- more states: the 12 network nodes plus three coolant cells in the hose from the outlet
  to the sensor boss (plug flow with mixing, losing heat to the under-hood air) and the
  sensor body itself (first-order lag): 16 states against the model's 12;
- a transport delay (the hose at the pump's flow, plus one sample of bus latency), sensor
  noise (0.05 K rms), quantisation (0.1 K) and a sensor lag (1 s);
- optional effects, in forms that differ from the library's (other nodes, exponents,
  thresholds), so that the library's effect approximates rather than copies them.

With `reference=True` a run also logs the test bed's head thermocouples (valve bridge, head
jacket coolant: the plant's nodes through a thermocouple's lag, noise and quantum); the
'benchmap' route is an operating-point map on a test bed. Its head shares the model's
structure, so it proves the mechanics of a bench calibration, never its accuracy.

Used by the tests and by `vtms-ecu bench calibration --matrix` (the per-effect matrix).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from vtms_ecu.calibration import parameters as cp
from vtms_ecu.calibration.data import CHANNELS, Recording
from vtms_ecu.cycles import load_cycle
from vtms_ecu.model import effects as fx
from vtms_ecu.model.driver import drive
from vtms_ecu.model.effects import first_order_lag
from vtms_ecu.model.linalg import FloatArray
from vtms_ecu.model.network import Model, State
from vtms_ecu.model.params import BLOCK_LINER, CRANKCASE, ENGINE_OUTLET, ThermalParams
from vtms_ecu.model.simulate import Trace, simulate
from vtms_ecu.vehicle import Vehicle

ZERO_DEGC_K = 273.15

# The plant's "true" calibration: what a calibration should move the file's values towards.
TRUTH: dict[str, float] = {
    "heat_input_scale": 1.12,
    "htc_coolant": 0.85,
    "htc_oil": 1.2,
    "mass_shift": 0.08,
    "radiator_ua": 0.8,
    "air_path": 0.9,
    "ambient_loss": 1.3,
    "thermostat_offset_K": 2.0,
}

# ... and of the head, for the runs with reference channels.
REFERENCE_TRUTH: dict[str, float] = {
    "split_head": 1.1,
    "split_valve_bridge": 1.3,
    "split_speed_exponent": 0.15,
    "split_load_exponent": 0.25,
    "htc_valve_bridge": 0.8,
    "htc_head_floor": 1.5,
}
# The thermocouples: (node, lag [s], noise [K]).
THERMOCOUPLES = {
    "valve_bridge_degC": ("valve_bridge", 1.0, 0.2),
    "head_jacket_coolant_degC": ("head_jacket", 3.0, 0.1),
}

HOSE_CELLS = 3
HOSE_VOLUME_M3 = 0.15e-3  # outlet housing to the sensor boss
HOSE_COUPLING_W_PER_K = 4.0  # per cell, through the housing metal to the outlet coolant
# Per cell, to the under-hood air: 0.15 l in a 30 mm bore is 0.21 m of hose, 0.009 m2 of
# outer surface per cell; through 5 mm of rubber (about 50 W/(m2 K)) and natural convection
# plus radiation outside (12-15 W/(m2 K)) that is 0.09-0.13 W/K. It matters with the pump
# stopped (the hybrid's engine-off phases), when the stagnant hose drifts towards ambient.
HOSE_LOSS_W_PER_K = 0.1
SENSOR_TAU_S = 1.0
NOISE_K = 0.05
QUANTUM_K = 0.1


@dataclass(frozen=True)
class PlantSurfaceConvection(fx.SurfaceConvection):
    """Plant form: forced convection from crankcase and liner walls, h ~ v ** 0.7."""

    def patterns(self) -> list[FloatArray]:
        return [*fx._to_boundary(CRANKCASE), *fx._to_boundary(BLOCK_LINER)]

    def weights(self, ctx: fx.EffectContext, values: Sequence[Any]) -> tuple[Any, ...]:
        v = np.maximum(ctx.vehicle_speed_m_s, 0.0) / (100.0 * fx.KMH)
        g = values[0] * v**0.7
        return 0.7 * g, 0.7 * g * ctx.temp_ambient_K, 0.3 * g, 0.3 * g * ctx.temp_ambient_K


@dataclass(frozen=True)
class PlantEgrCooler(fx.EgrCooler):
    """Plant form: the EGR window closes between 5 and 11 bar."""

    full_bmep_Pa: ClassVar[float] = 5.0e5
    closed_bmep_Pa: ClassVar[float] = 11.0e5


@dataclass(frozen=True)
class PlantColdOilFriction(fx.ColdOilFriction):
    """Plant form: the extra friction fades out by 70 degC."""

    fade_K: ClassVar[float] = ZERO_DEGC_K + 70.0


# Library effect name -> (plant effect with its size). Sizes move the coolant engine-out
# channel by a few K on the routes below.
PLANT_EFFECTS: dict[str, fx.Effect] = {
    "surface_convection": PlantSurfaceConvection((60.0,)),
    "cabin_heater": fx.CabinHeater((150.0,)),
    "egr_cooler": PlantEgrCooler((0.05,)),
    "cold_oil_friction": PlantColdOilFriction((1.0,)),
    "sensor_lag": fx.SensorLag((25.0,)),
    "air_recirculation": fx.AirRecirculation((50.0,)),
    "thermostat_hysteresis": fx.ThermostatHysteresis((4.0,)),
}


def stop_start_route(repeats: int = 12) -> tuple[FloatArray, FloatArray]:
    """An urban stop-start route at 1 Hz [s, km/h]: launch, 50 km/h, stop, 40 s standstill."""
    one = np.concatenate(
        [
            np.linspace(0, 50, 15),
            np.full(60, 50.0),
            np.linspace(50, 0, 12),
            np.zeros(40),
        ]
    )
    v = np.concatenate([np.zeros(10), *([one] * repeats)])
    return np.arange(len(v), dtype=np.float64), v


# The operating-point map of a test bed: (speed [rpm], BMEP [bar]) held BENCH_HOLD_S each, in
# a serpentine over speed, the engine stopped BENCH_OFF_S after each speed (the stagnant head).
BENCH_SPEEDS_RPM = (1250.0, 2000.0, 2750.0, 3500.0)
BENCH_BMEPS_BAR = (2.0, 6.0, 10.0, 14.0)
BENCH_HOLD_S = 180
BENCH_OFF_S = 240


def bench_map() -> tuple[FloatArray, FloatArray, FloatArray]:
    """The map's schedule at 1 Hz: time [s], engine speed [rpm], BMEP [bar] (0 rpm: off)."""
    rpm, bmep = [np.zeros(30)], [np.zeros(30)]
    for i, n in enumerate(BENCH_SPEEDS_RPM):
        loads = BENCH_BMEPS_BAR if i % 2 == 0 else BENCH_BMEPS_BAR[::-1]
        for b in loads:
            rpm.append(np.full(BENCH_HOLD_S, n))
            bmep.append(np.full(BENCH_HOLD_S, b))
        rpm.append(np.zeros(BENCH_OFF_S))
        bmep.append(np.zeros(BENCH_OFF_S))
    r, b = np.concatenate(rpm), np.concatenate(bmep)
    return np.arange(len(r), dtype=np.float64), r, b


def route(name: str) -> tuple[FloatArray, FloatArray]:
    """Speed traces: 'nedc', 'wltc', 'stopstart', 'cruise[S]' (S seconds at 100 km/h),
    'constant:KMH:S', or several joined with '+' [s, km/h]."""
    parts = []
    for part in name.split("+"):
        if part == "stopstart":
            parts.append(stop_start_route()[1])
        elif part.startswith("constant:"):
            parts.append(np.asarray(load_cycle(part)[1]) * 3.6)
        elif part.startswith("cruise"):
            parts.append(np.full(int(part.removeprefix("cruise") or 600), 100.0))
        else:
            parts.append(np.asarray(load_cycle(part)[1]) * 3.6)
    v = np.concatenate(parts)
    return np.arange(len(v), dtype=np.float64), v


@dataclass(frozen=True)
class PlantRun:
    recording: Recording
    true_K: FloatArray  # the outlet coolant without sensor, noise or quantisation


def plant_params(
    vehicle: Vehicle, effects: Sequence[fx.Effect], reference: bool = False
) -> ThermalParams:
    base = dataclasses.replace(vehicle.thermal, effects=())
    values = {**TRUTH, **REFERENCE_TRUTH} if reference else TRUTH
    truth = cp.apply(base, values, vehicle_solid_cp(vehicle))
    return fx.with_effects(truth, [e for e in effects if not e.filters_measurement])


def vehicle_solid_cp(vehicle: Vehicle) -> tuple[float, ...]:
    """cp per solid of the reference vehicle file (the plant's materials)."""
    del vehicle
    return (900.0, 900.0, 900.0, 500.0, 500.0)


def run_plant(
    vehicle: Vehicle,
    route_name: str,
    ambient_degC: float,
    effects: Sequence[fx.Effect] = (),
    seed: int = 0,
    name: str | None = None,
    reference: bool = False,
) -> PlantRun:
    """Drive a route with the plant and return the recording a 1 Hz logger would capture.

    `reference`: also the head thermocouples (THERMOCOUPLES), the plant's head at
    REFERENCE_TRUTH.
    """
    amb_K = ambient_degC + ZERO_DEGC_K
    if route_name == "benchmap":
        t, rpm, bmep = bench_map()
        v_kmh = np.zeros(len(t))
        running = rpm > 0.0
        trace = Trace(t, rpm * np.pi / 30.0, bmep * 1e5, v_kmh, running, np.full(len(t), amb_K))
    else:
        t, v_kmh = route(route_name)
        d = drive(t, v_kmh / 3.6, vehicle.driveline)
        trace = Trace.from_drive(d, amb_K)
    params = plant_params(vehicle, effects, reference)
    dt = 0.5
    res = simulate(Model(params), trace, dt, State.uniform(amb_K))
    outlet = res.temps_K[:, ENGINE_OUTLET]
    mdot = res.channels["mdot_coolant_kg_s"]
    # The hose: HOSE_CELLS mixed cells fed by the outlet at the pump flow, losing a little heat.
    cells = np.full(HOSE_CELLS, amb_K)
    cell_c = (
        HOSE_VOLUME_M3 / HOSE_CELLS * params.coolant.density_kg_m3 * params.coolant.cp_J_per_kgK
    )
    g_loss = HOSE_LOSS_W_PER_K
    sensor = amb_K
    seen = np.empty(len(outlet))
    for k in range(len(outlet)):
        c_flow = mdot[k] * params.coolant.cp_J_per_kgK
        upstream = outlet[k]
        g_c = HOSE_COUPLING_W_PER_K
        for i in range(HOSE_CELLS):
            rate = (c_flow + g_loss + g_c) / cell_c
            target = (c_flow * upstream + g_loss * amb_K + g_c * outlet[k]) / (
                c_flow + g_loss + g_c
            )
            cells[i] = target + (cells[i] - target) * np.exp(-rate * dt)
            upstream = cells[i]
        sensor = upstream + (sensor - upstream) * np.exp(-dt / SENSOR_TAU_S)
        seen[k] = sensor
    # Sample at 1 Hz with one sample of latency, add noise and quantise.
    t_rec = t
    true_K = np.interp(t_rec, res.time_s, outlet)
    measured = np.interp(t_rec - 1.0, res.time_s, seen)
    for e in effects:
        if e.filters_measurement:
            measured = e.measure(t_rec, measured, e.values)
    rng = np.random.default_rng(seed)
    measured = measured + rng.normal(0.0, NOISE_K, len(measured))
    measured = np.round((measured - ZERO_DEGC_K) / QUANTUM_K) * QUANTUM_K + ZERO_DEGC_K
    signals = {
        "time_s": t_rec,
        "engine_speed_rpm": trace.engine_speed_rad_s * 30.0 / np.pi,
        "bmep_bar": trace.bmep_Pa / 1e5,
        "vehicle_speed_kmh": v_kmh,
        "ambient_temp_degC": np.full(len(t), ambient_degC),
        "engine_running": trace.engine_running.astype(np.float64),
        "coolant_engine_out_degC": measured - ZERO_DEGC_K,
    }
    channels = {"coolant_engine_out_degC": measured}
    if reference:
        for i, (ch, (node, tau, noise)) in enumerate(THERMOCOUPLES.items()):
            seen = first_order_lag(res.time_s, res.node(node), tau)
            tc = np.interp(t_rec, res.time_s, seen)
            tc = tc + np.random.default_rng([seed, i + 1]).normal(0.0, noise, len(tc))
            tc = np.round((tc - ZERO_DEGC_K) / QUANTUM_K) * QUANTUM_K + ZERO_DEGC_K
            channels[ch] = tc
            signals[ch] = tc - ZERO_DEGC_K
    rec = Recording(name or f"{route_name}@{ambient_degC:g}C", trace, channels, signals)
    assert set(rec.measured_K) <= set(CHANNELS)
    return PlantRun(rec, true_K)


# Calibration and validation routes of the proofs: cold starts that run into hot operation.
# Validation lies outside the calibration's ambients on both sides: a summer trip with the
# heater off and a cold NEDC at -7 degC (the regulation's low-temperature test) that never
# leaves the warm-up. An effect the base parameters mimic on the calibration trips (heat
# input, losses, heat transfer bent to match) then shows where the mimicry does not carry
# over: the cabin heater at full demand, cold-oil friction for longer, the EGR heat of a
# long part-load warm-up, the crankcase's convection at other speeds.
CALIBRATION_ROUTES = (("nedc+wltc", 15.0), ("cruise900+stopstart", 5.0))
VALIDATION_ROUTES = (("wltc+stopstart", 25.0), ("nedc", -7.0))


Routes = Sequence[tuple[str, float]]


def plant_datasets(
    vehicle: Vehicle,
    effects: Sequence[fx.Effect] = (),
    seed: int = 0,
    cal_routes: Routes = CALIBRATION_ROUTES,
    val_routes: Routes = VALIDATION_ROUTES,
) -> tuple[list[Recording], list[Recording]]:
    cal = [
        run_plant(vehicle, r, a, effects, seed + i).recording for i, (r, a) in enumerate(cal_routes)
    ]
    val = [
        run_plant(vehicle, r, a, effects, seed + 10 + i).recording
        for i, (r, a) in enumerate(val_routes)
    ]
    return cal, val
