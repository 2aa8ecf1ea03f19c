"""A route through the plant -> the measured table (generic columns) and the truth table.

The table has exactly the columns ``vtms-ecu import --preset generic`` reads, plus the bench's
reference channels; the truth holds the true temperatures at the reference channels' places
(no lag, noise or fault), sampled at the same times.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from vtms_ecu.model.driver import drive
from vtms_ecu.vehicle import Vehicle

from .effects import make_effects
from .layout import IDX
from .plant import Plant
from .properties import ZERO_DEGC_K
from .records import PlantInputs, PlantState, PlantTrace
from .routes import BenchStep, Route
from .sensors import OIL_SENDER, PRODUCTION_COOLANT, THERMOCOUPLE, SensorFault, SensorModel

RPM = math.pi / 30.0

#: Measured channel -> (plant cell, sensor model). The first is the production sensor.
CHANNELS: dict[str, tuple[str, SensorModel]] = {
    "coolant_engine_out_degC": ("outlet", PRODUCTION_COOLANT),
    "valve_bridge_degC": ("vb_tc", THERMOCOUPLE),
    "head_jacket_coolant_degC": ("head_dead", THERMOCOUPLE),
    "oil_temp_degC": ("sump_oil", OIL_SENDER),
}
#: A steady bench point: every watched cell changed less than this over the last window.
STEADY_K, STEADY_WINDOW_S, CHUNK_S = 0.3, 60.0, 30.0


@dataclass(frozen=True)
class PlantRun:
    route: Route
    table: pd.DataFrame  # generic columns + reference channels
    truth: pd.DataFrame  # time_s + the true temperatures of the channels [degC]
    trace: PlantTrace = field(repr=False)

    def write(self, out_dir: str | Path, stem: str | None = None) -> tuple[Path, Path]:
        """``<stem>.csv`` and ``<stem>.truth.csv`` in ``out_dir``; returns both paths."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        stem = stem or self.route.label.replace("@", "_").replace("+", "_")
        table, truth = out / f"{stem}.csv", out / f"{stem}.truth.csv"
        self.table.to_csv(table, index=False, float_format="%.6g")
        self.truth.to_csv(truth, index=False, float_format="%.6g")
        return table, truth


def run_route(
    vehicle: Vehicle,
    route: Route,
    *,
    seed: int = 0,
    dt_s: float = 0.1,
    sample_s: float = 1.0,
    faults: Mapping[str, tuple[SensorFault, ...]] | None = None,
    initial: PlantState | None = None,
) -> PlantRun:
    """Drive ``route`` with the plant; readings with the channels' sensor models and faults."""
    plant = Plant(vehicle, make_effects(route.effects))
    amb_K = route.ambient_degC + ZERO_DEGC_K
    if route.speed_kmh is not None:
        t = np.arange(len(route.speed_kmh), dtype=np.float64)
        d = drive(t, np.asarray(route.speed_kmh) / 3.6, vehicle.driveline)
        trace = plant.simulate(PlantInputs.from_drive(d, amb_K, dt_s), initial)
    else:
        trace = _run_bench(plant, vehicle, route, amb_K, dt_s, initial)
    return _tables(route, trace, seed, sample_s, faults or {})


def _bench_inputs(
    t0: float,
    n0: float,
    b0: float,
    step: BenchStep,
    duration: float,
    vehicle: Vehicle,
    amb_K: float,
    dt: float,
) -> PlantInputs:
    dl = vehicle.driveline
    t = t0 + np.arange(0.0, duration + 1e-9, dt)
    frac = np.clip((t - t0) / max(step.ramp_s, 1e-9), 0.0, 1.0)
    n = n0 + (step.speed_rpm * RPM - n0) * frac
    full = np.interp(n, dl.full_load_speed_rad_s, dl.full_load_bmep_Pa)
    bmep = np.minimum(b0 + (step.bmep_bar * 1e5 - b0) * frac, full)
    bmep = np.maximum(bmep, dl.motoring_bmep_Pa)
    fifth = dl.gear_ratios[min(4, len(dl.gear_ratios) - 1)] * dl.final_drive_ratio
    one = np.ones(len(t))
    return PlantInputs(
        time_s=t,
        engine_speed_rad_s=n,
        bmep_Pa=bmep,
        engine_running=one,
        fuel_cut_off=(bmep <= dl.motoring_bmep_Pa + 1.0).astype(np.float64),
        vehicle_speed_m_s=n * dl.wheel_radius_m / fifth,
        ambient_K=amb_K * one,
        wheel_power_W=0.0 * one,  # an engine bench: no gearbox
    )


def _run_bench(
    plant: Plant,
    vehicle: Vehicle,
    route: Route,
    amb_K: float,
    dt: float,
    initial: PlantState | None,
) -> PlantTrace:
    pieces: list[PlantTrace] = []
    state = initial
    t0, n0, b0 = 0.0, vehicle.driveline.idle_speed_rad_s, 0.0
    watched = [IDX[c] for c, _ in CHANNELS.values()]
    for step in route.bench:
        held = 0.0
        first = step.ramp_s + (step.hold_s if not step.steady else min(step.hold_s, CHUNK_S))
        duration = first
        while True:
            inp = _bench_inputs(t0, n0, b0, step, duration, vehicle, amb_K, dt)
            tr = plant.simulate(inp, state)
            pieces.append(tr)
            state, t0 = tr.final, float(tr.time_s[-1])
            n0, b0 = float(inp.engine_speed_rad_s[-1]), float(inp.bmep_Pa[-1])
            held += duration
            step = _held(step)
            if not _needs_more(pieces, held, step, watched, dt):
                break
            duration = CHUNK_S
    return _join(pieces)


def _held(step: BenchStep) -> BenchStep:
    """The same point, already reached: no ramp for the next chunk."""
    return dataclasses.replace(step, ramp_s=0.0)


def _needs_more(
    pieces: list[PlantTrace], held: float, step: BenchStep, watched: list[int], dt: float
) -> bool:
    if not step.steady:
        return False
    if held < step.hold_s:
        return True
    if held >= step.max_s:
        return False
    window = round(STEADY_WINDOW_S / dt)
    temps = np.concatenate([p.temps_K[1:] for p in pieces[-4:]])[-window:, watched]
    return bool(np.ptp(temps, axis=0).max() >= STEADY_K)


def _cat(parts: list[object], name: str) -> np.ndarray:
    arrays = [getattr(p, name) for p in parts]
    return np.concatenate([arrays[0]] + [a[1:] for a in arrays[1:]])


def _join(pieces: list[PlantTrace]) -> PlantTrace:
    """Consecutive runs (each starting where the last ended) as one trace."""
    if len(pieces) == 1:
        return pieces[0]
    first = pieces[0]
    ops, ins = [p.op for p in pieces], [p.inputs for p in pieces]
    op = type(first.op)(**{f.name: _cat(ops, f.name) for f in dataclasses.fields(first.op)})
    inputs = PlantInputs(**{f.name: _cat(ins, f.name) for f in dataclasses.fields(PlantInputs)})
    energy: dict[str, float] = {}
    for p in pieces:
        for key, value in p.energy_J.items():
            energy[key] = energy.get(key, 0.0) + value
    return PlantTrace(
        time_s=_cat(pieces, "time_s"),
        temps_K=_cat(pieces, "temps_K"),
        lift=_cat(pieces, "lift"),
        fan_on=_cat(pieces, "fan_on"),
        mdot_coolant_kg_s=_cat(pieces, "mdot_coolant_kg_s"),
        saturation_K=_cat(pieces, "saturation_K"),
        inputs=inputs,
        op=op,
        energy_J=energy,
        stored_J=sum(p.stored_J for p in pieces),
        final=pieces[-1].final,
        capacity_J_per_K=first.capacity_J_per_K,
    )


def _tables(
    route: Route,
    tr: PlantTrace,
    seed: int,
    sample_s: float,
    faults: Mapping[str, tuple[SensorFault, ...]],
) -> PlantRun:
    unknown = set(faults) - set(CHANNELS)
    if unknown:
        raise ValueError(f"faults for unknown channel(s) {sorted(unknown)}; use {list(CHANNELS)}")
    t, inp = tr.time_s, tr.inputs
    ts = np.arange(t[0], t[-1] + 1e-9, sample_s)
    held = np.clip(np.searchsorted(t, ts + 1e-9) - 1, 0, len(t) - 1)  # grid index at or before
    table = pd.DataFrame(
        {
            "time_s": ts,
            "engine_speed_rpm": np.interp(ts, t, inp.engine_speed_rad_s) / RPM,
            "bmep_bar": np.interp(ts, t, inp.bmep_Pa) / 1e5,
            "vehicle_speed_kmh": np.interp(ts, t, inp.vehicle_speed_m_s) * 3.6,
            "ambient_temp_degC": np.interp(ts, t, inp.ambient_K) - ZERO_DEGC_K,
            "engine_running": inp.engine_running[held],
            "fan_duty_pct": tr.fan_on[held] * 100.0,
        }
    )
    truth: dict[str, np.ndarray] = {"time_s": ts}
    for i, (column, (cell, sensor)) in enumerate(CHANNELS.items()):
        true_K = tr.node(cell)
        model = dataclasses.replace(sensor, faults=faults.get(column, ()))
        rng = np.random.default_rng([seed, i])
        table[column] = model.measure(t, true_K, rng, at_s=ts) - ZERO_DEGC_K
        truth[column] = np.interp(ts, t, true_K) - ZERO_DEGC_K
    truth["valve_bridge_face_degC"] = np.interp(ts, t, tr.node("vb_face")) - ZERO_DEGC_K
    truth["thermostat_lift"] = np.interp(ts, t, tr.lift)
    truth["coolant_flow_kg_s"] = np.interp(ts, t, tr.mdot_coolant_kg_s)
    return PlantRun(route, table, pd.DataFrame(truth), tr)
