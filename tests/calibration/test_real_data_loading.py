"""Loading measured trips for calibration: logging gaps, overrun in the KIT preset, car files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from vtms_ecu.calibration import fit as ft
from vtms_ecu.calibration import parameters as cp
from vtms_ecu.calibration.data import (
    MAX_GAP_S,
    read_recording,
    recording_from_frame,
    split_at_gaps,
)
from vtms_ecu.calibration.fit import warm_up_times
from vtms_ecu.recordings import read_recording as read_table
from vtms_ecu.vehicle import load_vehicle, reference_vehicle_path

VEHICLES = reference_vehicle_path().parent
SEAT_FILE = VEHICLES / "seat_leon_2.0tdi.toml"
TOYOTA_FILE = VEHICLES / "toyota_etios_1.5.toml"


def _frame(time_s: np.ndarray, coolant_degC: np.ndarray) -> pd.DataFrame:
    n = len(time_s)
    return pd.DataFrame({
        "time_s": time_s,
        "engine_speed_rpm": np.full(n, 1500.0),
        "bmep_bar": np.full(n, 4.0),
        "vehicle_speed_kmh": np.full(n, 50.0),
        "ambient_temp_degC": np.full(n, 20.0),
        "coolant_engine_out_degC": coolant_degC,
    })  # fmt: skip


def test_a_recording_without_gaps_comes_back_unchanged() -> None:
    t = np.arange(0.0, 600.0, 1.0)
    rec = recording_from_frame(_frame(t, 20.0 + t / 10), "trip")
    assert split_at_gaps(rec) == [rec]


def test_a_logging_gap_splits_the_trip_and_each_piece_starts_from_its_own_reading() -> None:
    # 0-300 s, a gap of 600 s (the engine ran on: the coolant rose), 900-1500 s, then a gap
    # before 20 s of samples: too short a piece to keep.
    t = np.concatenate([np.arange(0, 301.0), np.arange(900, 1501.0), np.arange(1600, 1621.0)])
    rec = recording_from_frame(_frame(t, 20.0 + t / 20), "trip")
    pieces = split_at_gaps(rec)
    assert [p.name for p in pieces] == ["trip[0-300s]", "trip[905-1500s]"]
    # After the gap: 5 s later, when a logger holding values has polled them again.
    assert pieces[1].initial_K == pytest.approx(273.15 + 20.0 + 905 / 20)
    assert all(np.diff(p.trace.time_s).max() <= MAX_GAP_S for p in pieces)


def test_warm_up_time_is_not_reported_for_a_piece_that_starts_warm() -> None:
    base = load_vehicle(TOYOTA_FILE).thermal
    setup = ft.Setup(base=base, dt_s=2.0)
    t = np.arange(0.0, 400.0, 1.0)
    cold = recording_from_frame(_frame(t, 20.0 + t / 5), "cold")
    warm = recording_from_frame(_frame(t, np.full(len(t), 85.0)), "warm")
    preds = ft.predict_all(setup, ft.Candidate(cp.defaults()), [cold, warm])
    times = warm_up_times(preds)
    assert [w["recording"] for w in times] == ["cold"]
    assert times[0]["measured_s"] == 300.0  # 20 + t/5 reaches 80 degC at t = 300 s


def _kit_csv(path: Path, speed_kmh: np.ndarray, pedal_pct: np.ndarray) -> Path:
    """A KIT-shaped log at 1 Hz, every PID on every row (the reader forward-fills anyway)."""
    header = (
        "Time,Engine Coolant Temperature [Â°C],Intake Manifold Absolute Pressure [kPa],"
        "Engine RPM [RPM],Vehicle Speed Sensor [km/h],Intake Air Temperature [Â°C],"
        "Air Flow Rate from Mass Flow Sensor [g/s],Absolute Throttle Position [%],"
        "Ambient Air Temperature [Â°C],Accelerator Pedal Position D [%],"
        "Accelerator Pedal Position E [%]\n"
    )
    rows = []
    for i, (v, ped) in enumerate(zip(speed_kmh, pedal_pct, strict=True)):
        rpm = 800.0 if v < 1 else 2000.0
        clock = f"10:{i // 60:02d}:{i % 60:02d}.000"
        rows.append(f"{clock},60,120,{rpm},{v},20,30.0,80,15,{ped},{ped}\n")
    path.write_text(header + "".join(rows), encoding="utf-8")
    return path


def test_kit_released_pedal_at_steady_speed_is_powered_and_slowing_down_is_overrun(
    tmp_path,
) -> None:
    vehicle = load_vehicle(SEAT_FILE)
    # 60 s of idle (pedal released: the idle speed), 120 s at 120 km/h with the pedal released
    # (cruise control), 30 s coasting down at 1 m/s2 with the pedal released.
    speed = np.concatenate([np.zeros(60), np.full(120, 120.0), 120.0 - 3.6 * np.arange(1, 31)])
    pedal = np.full(len(speed), 14.1)
    pedal[:5] = 20.0  # the released minimum is the lowest pedal reading
    df = read_table(_kit_csv(tmp_path / "kit.csv", speed, pedal), "kit-seat-leon", vehicle)
    motoring_bar = vehicle.thermal.heat_input.motoring_bmep_Pa / 1e5
    cruise = df["time_s"].between(70, 175)
    coast = df["time_s"].between(186, 205)
    assert (df.loc[cruise, "bmep_bar"] > 0).all()  # fuelled: the air flow says how much
    assert (df.loc[coast, "bmep_bar"] == motoring_bar).all()


def _carobd_csv(path: Path, coolant_degC: float, intake_degC: float) -> Path:
    header = (
        "ENGINE_RUN_TINE (),ENGINE_RPM (),VEHICLE_SPEED (),ENGINE_LOAD (),"
        "COOLANT_TEMPERATURE (),INTAKE_AIR_TEMP ()\n"
    )
    rows = [
        f"{t}.000000, 800.000000, 0.000000, 30.000000, {coolant_degC + t}, {intake_degC},\n"
        for t in range(5)
    ]
    path.write_text(header + "".join(rows))
    return path


@pytest.mark.parametrize(
    ("coolant_degC", "intake_degC", "ambient_degC"),
    [(22.0, 24.0, 24.0),   # soaked: intake air at key-on is the ambient
     (70.0, 36.0, 27.0)],  # warm restart: the heat-soaked intake air is not; the default
)  # fmt: skip
def test_carobd_ambient_from_the_intake_air_of_a_soaked_start(
    tmp_path, coolant_degC, intake_degC, ambient_degC
) -> None:
    vehicle = load_vehicle(TOYOTA_FILE)
    path = _carobd_csv(tmp_path / "live.csv", coolant_degC, intake_degC)
    df = read_table(path, "carobd", vehicle)
    assert (df["ambient_temp_degC"] == ambient_degC).all()
    # An explicit ambient wins.
    df = read_table(path, "carobd", vehicle, ambient_degC=31.0)
    assert (df["ambient_temp_degC"] == 31.0).all()


@pytest.mark.data
def test_seat_motorway_trip_burns_a_plausible_amount_of_fuel(shared_data) -> None:
    """The heat input's fuel over a 104 km trip: 4-7 l/100 km for a 2.0 TDI on the motorway.

    With every released-pedal stretch taken as fuel cut (cruise control included) the same
    trip came out at 3.3 l/100 km, below what such a car can do at 80 km/h on average.
    """
    from scipy.interpolate import RegularGridInterpolator

    vehicle = load_vehicle(SEAT_FILE)
    path = next((shared_data / "kit_seat_leon").glob("2017-08-07_*.csv"))
    df = read_table(path, "kit-seat-leon", vehicle)
    hi = vehicle.thermal.heat_input
    fuel_map = RegularGridInterpolator(
        (np.asarray(hi.speed_breakpoints_rad_s), np.asarray(hi.bmep_breakpoints_Pa)),
        np.asarray(hi.fuel_power_W),
    )
    pts = np.column_stack([df["engine_speed_rpm"] * np.pi / 30, df["bmep_bar"] * 1e5])
    fuel_W = fuel_map(pts) * (df["engine_running"] > 0)
    t = df["time_s"].to_numpy()
    litres = np.trapezoid(fuel_W, t) / vehicle.engine.fuel_lhv_J_per_kg
    litres /= vehicle.engine.fuel_density_kg_m3 / 1e3
    km = np.trapezoid(df["vehicle_speed_kmh"] / 3.6, t) / 1e3
    assert km > 90
    assert 4.0 < litres / km * 100 < 7.0


@pytest.mark.data
def test_the_gap_of_a_real_trip_is_cut_out(shared_data) -> None:
    vehicle = load_vehicle(SEAT_FILE)
    path = next((shared_data / "kit_seat_leon").glob("2017-07-11_*.csv"))
    rec = read_recording(path, None, vehicle)
    pieces = split_at_gaps(rec)
    # 604 s without a row after 539 s: the warm-up before it, the hot rest after it.
    assert len(pieces) == 2
    assert pieces[0].initial_K < 273.15 + 30 < 273.15 + 80 < pieces[1].initial_K


@pytest.mark.data
@pytest.mark.parametrize(
    ("vehicle_file", "name"),
    [(SEAT_FILE, "kit_seat_leon/2018-03-01_Seat_Leon_RT_S_Normal.csv"),
     (TOYOTA_FILE, "carobd/live13.csv")],
    ids=["seat", "toyota"],
)  # fmt: skip
def test_car_files_follow_their_own_cars_warm_up_uncalibrated(
    shared_data, vehicle_file, name
) -> None:
    """The start files, before any fit, reach 80 degC within a few minutes of the car."""
    base = load_vehicle(vehicle_file).thermal
    rec = read_recording(shared_data / name, None, load_vehicle(vehicle_file))
    setup = ft.Setup(base=base, dt_s=2.0)
    pred = ft.predict(setup, ft.Candidate(cp.defaults()), rec)
    (w,) = warm_up_times([pred])
    # Start values, not a calibration: within 40 % of the measured warm-up time.
    assert abs(w["model_s"] - w["measured_s"]) < 0.4 * w["measured_s"]
