"""Vehicle and driver model: road load, gears, clutch, BMEP envelope, fuel cut-off, hybrid."""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vtms_ecu.cycles import load_cycle
from vtms_ecu.errors import ConfigError, DataError
from vtms_ecu.model.driver import DrivelineParams, DriveTrace, drive
from vtms_ecu.vehicle import reference_vehicle_path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

RPM = math.pi / 30.0
KMH = 1.0 / 3.6


def reference_table() -> dict[str, Any]:
    text = reference_vehicle_path().read_text()
    table: dict[str, Any] = tomllib.loads(text)["driveline"]
    return table


@pytest.fixture(scope="module")
def hybrid() -> DrivelineParams:
    return DrivelineParams.from_mapping(reference_table())


@pytest.fixture(scope="module")
def conventional(hybrid: DrivelineParams) -> DrivelineParams:
    return dataclasses.replace(hybrid, hybrid_engine_off=False)


@pytest.fixture(scope="module")
def nedc(conventional: DrivelineParams) -> DriveTrace:
    return drive(*load_cycle("nedc"), conventional)


def weights_s(t: np.ndarray) -> np.ndarray:
    """Trapezoidal quadrature weights of a sample grid."""
    w = np.gradient(t)
    w[[0, -1]] *= 0.5
    return w


def full_load_Pa(trace: DriveTrace, p: DrivelineParams) -> np.ndarray:
    return np.interp(trace.engine_speed_rad_s, p.full_load_speed_rad_s, p.full_load_bmep_Pa)


# --- the reference vehicle file --------------------------------------------------------------


def test_reference_file_converts_units_once(hybrid: DrivelineParams) -> None:
    assert hybrid.idle_speed_rad_s == pytest.approx(800.0 * RPM)
    assert hybrid.displacement_m3 == pytest.approx(1997e-6)
    assert hybrid.motoring_bmep_Pa == pytest.approx(-1.5e5)
    assert hybrid.upshift_speeds_m_s[0] == pytest.approx(16.0 * KMH)
    assert hybrid.hybrid_energy_window_J == pytest.approx(300.0 * 3600.0)
    assert hybrid.hybrid_engine_off is True


def test_full_load_matches_published_torque(hybrid: DrivelineParams) -> None:
    # 300 Nm at 1750 rpm (published); torque = BMEP * Vd / (4 pi).
    bmep = np.interp(1750 * RPM, hybrid.full_load_speed_rad_s, hybrid.full_load_bmep_Pa)
    assert bmep * hybrid.displacement_m3 / (4 * math.pi) == pytest.approx(300.0, rel=2e-3)
    # 120 kW at 3750 rpm published; the 300 Nm plateau gives 117.8 kW (see the TOML comment).
    bmep = np.interp(3750 * RPM, hybrid.full_load_speed_rad_s, hybrid.full_load_bmep_Pa)
    power_W = bmep * hybrid.displacement_m3 / (4 * math.pi) * 3750 * RPM
    assert power_W == pytest.approx(120e3, rel=0.02)


# --- NEDC behaviour --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("time_s", "speed_kmh", "gear"),
    [
        (20, 15, 1),  # urban part: 15 km/h in 1st
        (70, 32, 2),  # 32 km/h in 2nd
        (150, 50, 3),  # 50 km/h in 3rd
        (170, 35, 3),  # 35 km/h in 3rd after slowing from 50
        (860, 70, 5),  # extra-urban: 70 km/h in 5th
        (930, 50, 4),  # 50 km/h in 4th after slowing from 70
        (1080, 100, 6),
        (1120, 120, 6),
    ],
)
def test_nedc_gear_use(nedc: DriveTrace, time_s: int, speed_kmh: float, gear: int) -> None:
    assert nedc.time_s[time_s] == time_s
    assert nedc.vehicle_speed_m_s[time_s] == pytest.approx(speed_kmh * KMH)
    assert nedc.gear[time_s] == gear


def test_nedc_uses_every_gear(nedc: DriveTrace, conventional: DrivelineParams) -> None:
    assert set(np.unique(nedc.gear)) == set(range(len(conventional.gear_ratios) + 1))


def test_engine_speed_between_idle_and_max(nedc: DriveTrace, conventional: DrivelineParams) -> None:
    assert nedc.engine_running.all()
    assert nedc.engine_speed_rad_s.min() >= conventional.idle_speed_rad_s - 1e-9
    assert nedc.engine_speed_rad_s.max() <= conventional.max_engine_speed_rad_s + 1e-9


@pytest.mark.parametrize("cycle", ["nedc", "wltc", "constant:191:300"])
def test_bmep_within_motoring_and_full_load(cycle: str, conventional: DrivelineParams) -> None:
    trace = drive(*load_cycle(cycle), conventional)
    assert np.all(trace.bmep_Pa <= full_load_Pa(trace, conventional) + 1e-6)
    assert np.all(trace.bmep_Pa >= conventional.motoring_bmep_Pa - 1e-6)


def test_fuel_cut_off_when_decelerating(nedc: DriveTrace, conventional: DrivelineParams) -> None:
    accel = np.gradient(nedc.vehicle_speed_m_s, nedc.time_s)
    # From 2nd gear up, motoring drag (1.5 bar = 23.8 Nm, * 7.66 / 0.92 / 0.335 m = 590 N in
    # 2nd) and road load (< 300 N below 50 km/h) retard the 1945 kg effective mass by less
    # than 0.46 m/s2: braking harder than 0.6 m/s2 needs fuel cut-off and the brakes.
    braking = (accel < -0.6) & (nedc.gear >= 2)
    assert braking.sum() > 40
    assert conventional.motoring_bmep_Pa < 0.0
    assert np.all(nedc.fuel_cut_off[braking])
    np.testing.assert_allclose(nedc.bmep_Pa[braking], conventional.motoring_bmep_Pa)
    assert not np.any(nedc.fuel_cut_off & (accel > 0.0))


def test_standstill_idles_with_accessory_load(
    nedc: DriveTrace, conventional: DrivelineParams
) -> None:
    standing = nedc.vehicle_speed_m_s == 0.0
    standing &= np.gradient(nedc.vehicle_speed_m_s, nedc.time_s) <= 0.0
    assert standing.sum() > 250  # NEDC idles about 280 s
    np.testing.assert_allclose(nedc.engine_speed_rad_s[standing], conventional.idle_speed_rad_s)
    assert np.all(nedc.gear[standing] == 0)
    torque_Nm = conventional.accessory_power_W / conventional.idle_speed_rad_s
    np.testing.assert_allclose(
        nedc.bmep_Pa[standing], torque_Nm * 4 * math.pi / conventional.displacement_m3
    )


def test_launch_slips_the_clutch(nedc: DriveTrace, conventional: DrivelineParams) -> None:
    # t = 11..14 s: 0 -> 15 km/h in 1st; locked 1st gear is below 1100 rpm under 9.9 km/h.
    launch = slice(11, 14)
    assert np.all(nedc.gear[launch] == 1)
    np.testing.assert_allclose(
        nedc.engine_speed_rad_s[launch], conventional.clutch_launch_speed_rad_s
    )
    assert np.all(nedc.bmep_Pa[launch] > 0.0)


def test_nedc_positive_wheel_energy(nedc: DriveTrace, conventional: DrivelineParams) -> None:
    """Bounds from the road-load equation, for this vehicle over the NEDC (11.01 km).

    Rolling: c_r m g d = 0.010 * 1870 kg * 9.81 m/s2 * 11013 m = 0.561 kWh.
    Aero:    rho/2 cd A integral(v^3 dt) = 0.6 * 0.32 * 2.55 m2 * 3.99e6 m3/s2 = 0.543 kWh.
    The cycle starts and ends at rest, so positive wheel energy is at least that road-load
    loss, 1.104 kWh, and at most that plus all kinetic energy gained (f m sum(d(v^2)/2 > 0)
    = 0.663 kWh, if every gain were braked away): 1.10 .. 1.77 kWh, i.e. 10.0 .. 16.0 kWh per
    100 km. (Per cycle, not per 100 km: ~1-1.6 kWh over the NEDC is typical of a 1.5-2 t car.)
    """
    w = weights_s(nedc.time_s)
    positive_kWh = float(np.sum(np.maximum(nedc.wheel_power_W, 0.0) * w)) / 3.6e6
    assert 1.10 <= positive_kWh <= 1.77
    distance_km = float(np.sum(nedc.vehicle_speed_m_s * w)) / 1e3
    assert 10.0 <= positive_kWh / distance_km * 100 <= 16.0


@pytest.mark.parametrize("cycle", ["nedc", "wltc"])
def test_wheel_energy_balance(cycle: str, conventional: DrivelineParams) -> None:
    # Over a cycle from rest to rest the net wheel work equals the road-load loss; the
    # central-difference acceleration and the trapezoidal sum close it to about 0.1 %.
    p = conventional
    t, v = load_cycle(cycle)
    trace = drive(t, v, p)
    w = weights_s(t)
    net_J = np.sum(trace.wheel_power_W * w)
    moving = v > 0.0
    road_N = p.rolling_resistance_coefficient * p.vehicle_mass_kg * 9.80665 * moving
    road_N = road_N + 0.5 * p.air_density_kg_m3 * p.drag_coefficient * p.frontal_area_m2 * v**2
    assert net_J == pytest.approx(np.sum(road_N * v * w), rel=5e-3)


# --- steady high speed: the torque path, both ways -------------------------------------------


@pytest.mark.parametrize("speed_kmh", [90, 120, 160, 191])
def test_steady_speed_bmep_consistent_with_road_load(
    speed_kmh: float, conventional: DrivelineParams
) -> None:
    p = dataclasses.replace(conventional, accessory_power_W=0.0)
    trace = drive(*load_cycle(f"constant:{speed_kmh}:300"), p)
    k = -10  # well after the ramp
    omega = trace.engine_speed_rad_s[k]
    engine_W = trace.bmep_Pa[k] * p.displacement_m3 * omega / (4 * math.pi)
    assert trace.wheel_power_W[k] == pytest.approx(engine_W * p.driveline_efficiency, rel=0.01)
    v = speed_kmh * KMH
    road_W = (
        p.rolling_resistance_coefficient * p.vehicle_mass_kg * 9.80665
        + 0.5 * p.air_density_kg_m3 * p.drag_coefficient * p.frontal_area_m2 * v**2
    ) * v
    assert trace.wheel_power_W[k] == pytest.approx(road_W, rel=1e-9)


def test_rated_speed_reached_in_top_gear(conventional: DrivelineParams) -> None:
    # 191 km/h in 6th is 3739 rpm, within 1 % of the rated 3750 rpm, below full load.
    trace = drive(*load_cycle("constant:191:300"), conventional)
    assert trace.gear[-1] == 6
    assert trace.engine_speed_rad_s[-1] == pytest.approx(3750 * RPM, rel=0.01)
    assert trace.bmep_Pa[-1] < full_load_Pa(trace, conventional)[-1]


def test_full_load_clips_a_hard_acceleration(conventional: DrivelineParams) -> None:
    # 2.5 m/s2 from 150 km/h needs ~170 kW at the wheels: the engine gives its full load.
    t = np.arange(0.0, 11.0)
    v = 150 * KMH + 2.5 * t
    trace = drive(t, v, conventional)
    np.testing.assert_allclose(trace.bmep_Pa[1:-1], full_load_Pa(trace, conventional)[1:-1])
    assert np.all(trace.wheel_power_W[1:-1] > 150e3)


def test_overrun_multiplies_by_efficiency(conventional: DrivelineParams) -> None:
    # Coasting down at 0.5 m/s2 in 6th: engine torque = wheel torque * eta / ratio (< 0);
    # motoring is lowered so that the demanded torque is not clipped.
    p = dataclasses.replace(conventional, accessory_power_W=0.0, motoring_bmep_Pa=-9e5)
    t = np.arange(0.0, 21.0)
    v = 120 * KMH - 0.5 * t
    trace = drive(t, v, p)
    k = 10
    torque_Nm = trace.bmep_Pa[k] * p.displacement_m3 / (4 * math.pi)
    wheel_torque_Nm = trace.wheel_power_W[k] / v[k] * p.wheel_radius_m
    ratio = p.overall_ratios[trace.gear[k] - 1]
    assert trace.gear[k] == 6
    assert wheel_torque_Nm < 0.0
    assert not trace.fuel_cut_off[k]
    assert torque_Nm == pytest.approx(wheel_torque_Nm * p.driveline_efficiency / ratio)


def test_gear_hysteresis_does_not_hunt(conventional: DrivelineParams) -> None:
    # Up to 20 km/h (2nd), then oscillate 14.5..15.5 km/h: between the 2->1 downshift
    # (14 km/h) and the 1->2 upshift (16 km/h), so 2nd gear holds.
    t = np.arange(0.0, 60.0)
    v = np.minimum(t, 20.0) * KMH
    v[25:] = (15.0 + 0.5 * np.sin(t[25:])) * KMH
    trace = drive(t, v, conventional)
    assert np.all(trace.gear[30:] == 2)


# --- hybrid engine-off phases ----------------------------------------------------------------


def test_no_engine_off_without_hybrid(nedc: DriveTrace) -> None:
    assert nedc.engine_running.all()


def test_hybrid_engine_off_phases(hybrid: DrivelineParams) -> None:
    trace = drive(*load_cycle("nedc"), hybrid)
    off = ~trace.engine_running
    assert 100 < off.sum() < trace.time_s.size
    assert np.all(trace.engine_speed_rad_s[off] == 0.0)
    assert np.all(trace.bmep_Pa[off] == 0.0)
    assert np.all(trace.gear[off] == 0)
    running = trace.engine_running
    assert np.all(trace.engine_speed_rad_s[running] >= hybrid.idle_speed_rad_s - 1e-9)
    # a long stop (t = 28..49 s) ends with the engine off
    assert not trace.engine_running[45]
    # the 120 km/h stretch needs the engine
    assert trace.engine_running[1110:1125].all()


def test_hybrid_stops_after_delay_at_standstill(hybrid: DrivelineParams) -> None:
    p = dataclasses.replace(hybrid, hybrid_stop_delay_s=3.0, hybrid_min_engine_on_s=0.0)
    t = np.arange(0.0, 10.0)
    trace = drive(t, np.zeros_like(t), p)
    assert trace.engine_running[:3].all()
    assert not trace.engine_running[3:].any()


def test_hybrid_empty_battery_keeps_engine_on(hybrid: DrivelineParams) -> None:
    # 20 km/h takes 1.1 kW at the wheels, 1.4 kW from the battery: 50 kJ last about 20 s
    # of electric drive (after the 4 s minimum engine run from key-on), then the engine runs.
    t = np.arange(0.0, 600.0)
    v = np.minimum(t, 5.5) * 1.0
    small = dataclasses.replace(hybrid, hybrid_energy_window_J=50e3)
    trace = drive(t, v, small, initial_battery_energy_J=50e3)
    running = trace.engine_running
    assert not running[5:20].any()
    assert running[30:-1].all()  # the last sample weighs half: the remainder may cover it
    empty = drive(t, v, small, initial_battery_energy_J=0.0)
    assert empty.engine_running[10:].all()


def test_drive_is_fast_on_wltc(hybrid: DrivelineParams) -> None:
    t, v = load_cycle("wltc")
    best_s = math.inf
    for _ in range(5):
        start = time.perf_counter()
        drive(t, v, hybrid)
        best_s = min(best_s, time.perf_counter() - start)
    assert best_s < 0.05  # ~2 ms on a laptop; 50 ms is the budget


# --- properties ------------------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(
    accel=st.lists(st.floats(-3.0, 3.0), min_size=2, max_size=200),
    hybrid_on=st.booleans(),
)
def test_envelope_holds_for_any_trace(
    accel: list[float], hybrid_on: bool, hybrid: DrivelineParams
) -> None:
    p = dataclasses.replace(hybrid, hybrid_engine_off=hybrid_on)
    t = np.arange(len(accel) + 1, dtype=float)
    v = np.clip(np.concatenate(([0.0], np.cumsum(accel))), 0.0, 190 * KMH)
    trace = drive(t, v, p)
    on = trace.engine_running
    omega = trace.engine_speed_rad_s
    assert np.all(omega[on] >= p.idle_speed_rad_s - 1e-9)
    assert np.all(omega[on] <= p.max_engine_speed_rad_s + 1e-9)
    assert np.all(omega[~on] == 0.0)
    assert np.all(trace.bmep_Pa <= full_load_Pa(trace, p) + 1e-6)
    assert np.all(trace.bmep_Pa[on] >= p.motoring_bmep_Pa - 1e-6)
    assert np.all((trace.gear >= 0) & (trace.gear <= len(p.gear_ratios)))
    assert np.all(np.isfinite(trace.bmep_Pa))


def test_trace_arrays_are_read_only(nedc: DriveTrace) -> None:
    with pytest.raises(ValueError, match="read-only"):
        nedc.bmep_Pa[0] = 0.0


@pytest.mark.parametrize(
    ("t", "v", "match"),
    [
        ([0.0, 1.0], [0.0], "must be equal"),
        ([0.0], [0.0], "at least 2"),
        ([0.0, 1.0, 1.0], [0.0, 1.0, 2.0], "strictly increasing"),
        ([0.0, 1.0], [0.0, -1.0], ">= 0"),
        ([0.0, 1.0], [0.0, math.nan], "finite"),
    ],
)
def test_bad_trace(t: list[float], v: list[float], match: str, hybrid: DrivelineParams) -> None:
    with pytest.raises(DataError, match=match):
        drive(np.array(t), np.array(v), hybrid)


# --- validation of the [driveline] table ----------------------------------------------------


def with_value(key: str, value: object) -> dict[str, Any]:
    table = reference_table()
    table[key] = value
    return table


@pytest.mark.parametrize(
    ("key", "value", "named", "message"),
    [
        ("vehicle_mass_kg", 0.0, "vehicle_mass_kg", "outside [100"),
        ("vehicle_mass_kg", "1870", "vehicle_mass_kg", "expected a number"),
        ("vehicle_mass_kg", math.inf, "vehicle_mass_kg", "not finite"),
        ("vehicle_mass_kg", math.nan, "vehicle_mass_kg", "not finite"),
        ("rotating_mass_factor", 0.9, "rotating_mass_factor", "outside [1"),
        ("frontal_area_m2", -2.5, "frontal_area_m2", "outside"),
        ("drag_coefficient", True, "drag_coefficient", "expected a number"),
        ("rolling_resistance_coefficient", 0.5, "rolling_resistance_coefficient", "outside"),
        ("air_density_kg_m3", 0.0, "air_density_kg_m3", "outside"),
        ("wheel_radius_m", 335, "wheel_radius_m", "outside"),
        ("gear_ratios", [3.42, 1.86, 1.86, 0.92, 0.74, 0.60], "gear_ratios", "strictly decreasing"),
        ("gear_ratios", [], "gear_ratios", "non-empty list"),
        ("gear_ratios", 3.42, "gear_ratios", "non-empty list"),
        ("gear_ratios", [3.42, 1.86, 1.21, 0.92, 0.74], "upshift_speeds_kmh", "expected 4 values"),
        ("final_drive_ratio", -4.12, "final_drive_ratio", "outside"),
        ("driveline_efficiency", 1.2, "driveline_efficiency", "outside"),
        ("displacement_cm3", 0, "displacement_cm3", "outside"),
        ("idle_speed_rpm", 5000.0, "max_engine_speed_rpm", "must exceed idle_speed_rpm"),
        ("max_engine_speed_rpm", 700.0, "max_engine_speed_rpm", "must exceed idle_speed_rpm"),
        ("max_engine_speed_rpm", 5000.0, "full_load_speed_rpm", "must span"),
        (
            "full_load_speed_rpm",
            [800.0, 1750.0, 1750.0, 4500.0],
            "full_load_speed_rpm",
            "strictly increasing",
        ),
        ("full_load_speed_rpm", [1000.0, 4500.0], "full_load_bmep_bar", "expected 2 values"),
        ("full_load_bmep_bar", [8.0, 18.0], "full_load_bmep_bar", "expected 8 values"),
        (
            "full_load_bmep_bar",
            [8.18, 11.01, 14.47, 17.3, 18.88, 18.88, 15.73, -1.0],
            "full_load_bmep_bar",
            "[7]",
        ),
        (
            "full_load_bmep_bar",
            [8.18, 11.01, 14.47, 17.3, 18.88, 18.88, 15.73, "x"],
            "full_load_bmep_bar",
            "[7]",
        ),
        ("motoring_bmep_bar", 0.5, "motoring_bmep_bar", "outside [-10, 0]"),
        ("upshift_speeds_kmh", [16.0, 34.0, 52.0, 62.0], "upshift_speeds_kmh", "expected 5 values"),
        (
            "upshift_speeds_kmh",
            [16.0, 34.0, 30.0, 62.0, 85.0],
            "upshift_speeds_kmh",
            "strictly increasing",
        ),
        (
            "upshift_speeds_kmh",
            [45.0, 50.0, 52.0, 62.0, 85.0],
            "upshift_speeds_kmh",
            "above max_engine_speed_rpm",
        ),
        (
            "upshift_speeds_kmh",
            [14.0, 34.0, 52.0, 62.0, 85.0],
            "downshift_speeds_kmh",
            "downshift_speeds_kmh[0]",
        ),
        (
            "downshift_speeds_kmh",
            [10.0, 22.0, 40.0, 52.0, 72.0],
            "downshift_speeds_kmh",
            "below idle_speed_rpm",
        ),
        ("clutch_launch_speed_rpm", 600.0, "clutch_launch_speed_rpm", "between idle and max"),
        ("clutch_disengage_speed_kmh", -1.0, "clutch_disengage_speed_kmh", "outside"),
        ("accessory_power_W", -400.0, "accessory_power_W", "outside"),
        ("hybrid_engine_off", 1, "hybrid_engine_off", "expected true or false"),
        ("hybrid_stop_delay_s", -2.0, "hybrid_stop_delay_s", "outside"),
        ("hybrid_electric_speed_max_kmh", 1000.0, "hybrid_electric_speed_max_kmh", "outside"),
        (
            "hybrid_electric_power_max_W",
            30000.0,
            "hybrid_electric_power_max_W",
            "exceeds hybrid_machine_power_max_W",
        ),
        ("hybrid_machine_power_max_W", 0.0, "hybrid_machine_power_max_W", "outside"),
        ("hybrid_energy_window_Wh", -1.0, "hybrid_energy_window_Wh", "outside"),
        ("hybrid_electric_efficiency", 0.0, "hybrid_electric_efficiency", "outside"),
        ("hybrid_regen_efficiency", 1.5, "hybrid_regen_efficiency", "outside"),
        ("hybrid_min_engine_on_s", math.inf, "hybrid_min_engine_on_s", "not finite"),
    ],
)
def test_validation_names_the_field(key: str, value: object, named: str, message: str) -> None:
    # `named` is the key the message points at: the changed one, or for a cross-check the
    # key the check is attached to.
    with pytest.raises(ConfigError) as excinfo:
        DrivelineParams.from_mapping(with_value(key, value))
    text = str(excinfo.value)
    assert f"driveline.{named}" in text
    assert message in text


@pytest.mark.parametrize("key", sorted(reference_table()))
def test_every_key_is_required(key: str) -> None:
    table = reference_table()
    del table[key]
    with pytest.raises(ConfigError, match=rf"driveline\.{key}: missing"):
        DrivelineParams.from_mapping(table)


def test_unknown_key_is_an_error_with_a_hint() -> None:
    table = reference_table()
    table["idle_speed_rmp"] = table.pop("idle_speed_rpm")
    with pytest.raises(ConfigError) as excinfo:
        DrivelineParams.from_mapping(table)
    text = str(excinfo.value)
    assert "driveline.idle_speed_rmp: unknown key (did you mean idle_speed_rpm?)" in text
    assert "driveline.idle_speed_rpm: missing" in text


def test_where_prefixes_the_path() -> None:
    with pytest.raises(ConfigError, match=r"^vehicle\.driveline\.vehicle_mass_kg: "):
        DrivelineParams.from_mapping(with_value("vehicle_mass_kg", -1), where="vehicle.driveline")


def test_not_a_table() -> None:
    with pytest.raises(ConfigError, match="driveline: expected a table"):
        DrivelineParams.from_mapping([1, 2])  # type: ignore[arg-type]


def test_integers_are_accepted_as_numbers() -> None:
    params = DrivelineParams.from_mapping(with_value("vehicle_mass_kg", 1870))
    assert isinstance(params.vehicle_mass_kg, float)
