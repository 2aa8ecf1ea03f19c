"""Generated recordings for tests and benchmarks: drives of legal cycles as `generic` tables.

Each recording strings cycles together up to the wanted duration (a seeded choice of WLTC, NEDC
and constant-speed legs), at an ambient temperature of its own, sampled at 1 Hz like an OBD log.
The "measured" coolant temperature comes from a plant: the vehicle's model with its heat input
scaled by `plant_heat_scale`, plus sensor noise (0.05 K) and 0.1 K quantisation, so that a
calibration has something to find.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from vtms_ecu.cycles import load_cycle
from vtms_ecu.model.driver import drive
from vtms_ecu.model.network import Model, State
from vtms_ecu.model.params import ENGINE_OUTLET
from vtms_ecu.model.simulate import Trace, simulate
from vtms_ecu.vehicle import Vehicle

ZERO_DEGC_K = 273.15
LEGS = ("wltc", "nedc", "constant:90:600", "constant:50:900")
SENSOR_NOISE_K = 0.05
SENSOR_STEP_K = 0.1
PLANT_DT_S = 1.0  # the plant needs no finer step than its 1 Hz samples


def drive_trace(vehicle: Vehicle, duration_s: float, seed: int, ambient_degC: float) -> Trace:
    """A speed trace of seeded cycle legs cut to duration_s, through the driver model."""
    rng = np.random.default_rng(seed)
    times, speeds, offset = [], [], 0.0
    while offset < duration_s:
        t, v = load_cycle(str(rng.choice(LEGS)))
        t = t - t[0]
        times.append(t[:-1] + offset)
        speeds.append(v[:-1])
        offset += float(t[-1])
    time_s = np.concatenate(times)
    keep = time_s <= duration_s
    time_s, speed = time_s[keep], np.concatenate(speeds)[keep]
    return Trace.from_drive(drive(time_s, speed, vehicle.driveline), ambient_degC + ZERO_DEGC_K)


def plant_vehicle(vehicle: Vehicle, heat_scale: float) -> Vehicle:
    thermal = vehicle.thermal
    heat = dataclasses.replace(thermal.heat_input, scale=thermal.heat_input.scale * heat_scale)
    return dataclasses.replace(vehicle, thermal=dataclasses.replace(thermal, heat_input=heat))


def write_recording(
    path: Path,
    vehicle: Vehicle,
    duration_s: float,
    seed: int,
    ambient_degC: float,
    plant_heat_scale: float = 1.0,
) -> Path:
    """One generated recording as a `generic` CSV table (6 significant digits, as a logger)."""
    import pandas as pd

    trace = drive_trace(vehicle, duration_s, seed, ambient_degC)
    plant = plant_vehicle(vehicle, plant_heat_scale)
    result = simulate(
        Model(plant.thermal), trace, PLANT_DT_S, State.uniform(ambient_degC + ZERO_DEGC_K)
    )
    rng = np.random.default_rng(seed + 1_000_003)
    coolant_K = np.interp(trace.time_s, result.time_s, result.temps_K[:, ENGINE_OUTLET])
    coolant_K = coolant_K + rng.normal(0.0, SENSOR_NOISE_K, coolant_K.shape)
    coolant_degC = np.round((coolant_K - ZERO_DEGC_K) / SENSOR_STEP_K) * SENSOR_STEP_K
    table = pd.DataFrame(
        {
            "time_s": trace.time_s,
            "engine_speed_rpm": trace.engine_speed_rad_s * 30.0 / np.pi,
            "bmep_bar": trace.bmep_Pa / 1e5,
            "vehicle_speed_kmh": trace.vehicle_speed_m_s * 3.6,
            "ambient_temp_degC": trace.temp_ambient_K - ZERO_DEGC_K,
            "engine_running": trace.engine_running.astype(np.float64),
            "coolant_engine_out_degC": coolant_degC,
        }
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    table.to_csv(path, index=False, float_format="%.6g")
    return path


def write_fleet(
    folder: Path,
    vehicle: Vehicle,
    count: int,
    duration_s: float,
    seed: int = 0,
    plant_heat_scale: float = 1.0,
    suffix: str = ".csv",
) -> list[Path]:
    """`count` recordings trip_0000... with ambients spread over -10..35 degC."""
    ambients = np.linspace(-10.0, 35.0, count) if count > 1 else np.array([20.0])
    return [
        write_recording(
            folder / f"trip_{i:04d}{suffix}",
            vehicle,
            duration_s,
            seed + i,
            float(ambients[i]),
            plant_heat_scale,
        )
        for i in range(count)
    ]
