"""Vehicle and driver model: a speed trace in, the engine operating point out.

The thermal model needs engine speed, BMEP and whether the engine runs. Without CAN these
come from a speed trace (a legal cycle or a user's trace) driven through a backward-facing
longitudinal model: the trace is followed exactly, the road load it implies is carried back
through wheel, final drive and gearbox to the crankshaft and clipped to what the engine can
give (full load) or take (motoring with fuel cut-off; the brakes take the rest).

Glossary (SI inside; the vehicle file may give rpm, km/h, bar, cm3 or Wh where its key says so)
    vehicle_speed_m_s      longitudinal speed of the vehicle
    acceleration_m_s2      dv/dt from the trace by central differences
    traction_force_N       force at the tyre contact needed to follow the trace (< 0: retard)
    wheel_power_W          traction_force_N * vehicle_speed_m_s
    engine_speed_rad_s     crankshaft angular speed (0 when the engine is off)
    bmep_Pa                brake mean effective pressure, 4*pi*torque/displacement (4-stroke)
    gear                   engaged gear, 1..n; 0 is neutral or clutch open
    fuel_cut_off           engine dragged by the vehicle with no injection

Driveline efficiency applies both ways: in traction the engine gives wheel torque / (i * eta),
on overrun the wheels deliver engine torque * i = wheel torque * eta.
"""

# Unit suffixes keep their SI case (bmep_Pa, power_W), STYLE.md section 2; pep8-naming
# would lower-case them.

from __future__ import annotations

import difflib
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from vtms_ecu.errors import ConfigError, DataError

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.int64]

GRAVITY_M_S2 = 9.80665
RPM = 2.0 * math.pi / 60.0  # rad/s per rpm
KMH = 1.0 / 3.6  # m/s per km/h
BAR = 1.0e5  # Pa per bar
CM3 = 1.0e-6  # m3 per cm3
WH = 3600.0  # J per Wh

# Below this speed, and not accelerating, the vehicle stands (brakes hold it). 0.1 km/h
# sits under the noise of a measured wheel speed at rest and far under any driving speed.
STANDSTILL_SPEED_M_S = 0.1 * KMH
LAUNCH_ACCELERATION_M_S2 = 0.01


@dataclass(frozen=True)
class DrivelineParams:
    """Vehicle, driveline, engine envelope and driver behaviour; SI units, from a vehicle file.

    Gears: `upshift_speeds_m_s[b]` shifts gear b+1 -> b+2, `downshift_speeds_m_s[b]` shifts
    gear b+2 -> b+1 (hysteresis). In first gear under traction the clutch slips with the
    engine at `clutch_launch_speed_rad_s` until the locked speed exceeds it; decelerating below
    `clutch_disengage_speed_m_s` the clutch opens and the engine idles.
    """

    vehicle_mass_kg: float
    rotating_mass_factor: float  # effective inertial mass / vehicle mass
    frontal_area_m2: float
    drag_coefficient: float
    rolling_resistance_coefficient: float
    air_density_kg_m3: float
    wheel_radius_m: float
    gear_ratios: tuple[float, ...]  # gearbox ratios, first gear first
    final_drive_ratio: float
    driveline_efficiency: float  # gearbox and final drive, both directions
    displacement_m3: float
    idle_speed_rad_s: float
    max_engine_speed_rad_s: float
    full_load_speed_rad_s: tuple[float, ...]
    full_load_bmep_Pa: tuple[float, ...]
    motoring_bmep_Pa: float  # BMEP with fuel cut off (<= 0)
    upshift_speeds_m_s: tuple[float, ...]
    downshift_speeds_m_s: tuple[float, ...]
    clutch_launch_speed_rad_s: float
    clutch_disengage_speed_m_s: float
    accessory_power_W: float  # taken from the crankshaft whenever the engine is fuelled
    hybrid_engine_off: bool
    hybrid_stop_delay_s: float  # standstill time before the engine stops
    hybrid_electric_speed_max_m_s: float  # electric drive only below this speed
    hybrid_electric_power_max_W: float  # ... and below this wheel power
    hybrid_machine_power_max_W: float  # electric machine rating, caps regeneration
    hybrid_energy_window_J: float  # usable battery energy swing
    hybrid_electric_efficiency: float  # battery -> wheel
    hybrid_regen_efficiency: float  # wheel -> battery
    hybrid_min_engine_on_s: float  # once started, the engine runs at least this long

    @property
    def overall_ratios(self) -> tuple[float, ...]:
        """Engine speed / wheel speed per gear, first gear first."""
        return tuple(g * self.final_drive_ratio for g in self.gear_ratios)

    @classmethod
    def from_mapping(
        cls, mapping: Mapping[str, object], where: str = "driveline"
    ) -> DrivelineParams:
        """Validate a `[driveline]` table (keys carry their unit) into SI parameters."""
        return _parse(mapping, where)


@dataclass(frozen=True)
class DriveTrace:
    """Engine operating point along a speed trace; every array has the trace's length.

    `wheel_power_W` is what the trace demands at the wheels (< 0: to be braked or recovered);
    where it exceeds the engine's full load, BMEP is clipped and the trace is not met.
    """

    time_s: FloatArray
    vehicle_speed_m_s: FloatArray
    engine_speed_rad_s: FloatArray
    bmep_Pa: FloatArray
    engine_running: BoolArray
    gear: IntArray
    wheel_power_W: FloatArray
    fuel_cut_off: BoolArray


def drive(
    time_s: npt.ArrayLike,
    vehicle_speed_m_s: npt.ArrayLike,
    params: DrivelineParams,
    *,
    initial_battery_energy_J: float | None = None,
) -> DriveTrace:
    """Follow a speed trace and return the engine operating point at every sample.

    `initial_battery_energy_J` is the energy available for electric drive at the start
    (hybrid only; default half of `hybrid_energy_window_J`).
    """
    t = np.array(time_s, dtype=np.float64)
    v = np.array(vehicle_speed_m_s, dtype=np.float64)
    _check_trace(t, v)
    p = params

    accel = np.gradient(v, t)
    standstill = (v < STANDSTILL_SPEED_M_S) & (accel <= LAUNCH_ACCELERATION_M_S2)
    m_g = p.vehicle_mass_kg * GRAVITY_M_S2
    force_N = (
        p.rolling_resistance_coefficient * m_g
        + 0.5 * p.air_density_kg_m3 * p.drag_coefficient * p.frontal_area_m2 * v * v
        + p.rotating_mass_factor * p.vehicle_mass_kg * accel
    )
    force_N[standstill] = 0.0
    wheel_power_W = force_N * v
    wheel_torque_Nm = force_N * p.wheel_radius_m
    traction = force_N > 0.0

    # Gear: a speed schedule with hysteresis, one Schmitt trigger per gear boundary.
    gear = np.ones(v.shape, dtype=np.int64)
    for up_m_s, down_m_s in zip(p.upshift_speeds_m_s, p.downshift_speeds_m_s, strict=True):
        gear += _schmitt(v, up_m_s, down_m_s)
    ratios = np.array((0.0, *p.overall_ratios))
    wheel_speed_rad_s = v / p.wheel_radius_m
    locked_rad_s = wheel_speed_rad_s * ratios[gear]
    clutch_open = standstill | (
        ~traction & ((v < p.clutch_disengage_speed_m_s) | (locked_rad_s < p.idle_speed_rad_s))
    )
    gear[clutch_open] = 0
    slipping = (gear == 1) & traction & (locked_rad_s < p.clutch_launch_speed_rad_s)
    engine_speed_rad_s = np.where(gear == 0, p.idle_speed_rad_s, locked_rad_s)
    engine_speed_rad_s[slipping] = p.clutch_launch_speed_rad_s
    np.minimum(engine_speed_rad_s, p.max_engine_speed_rad_s, out=engine_speed_rad_s)

    # Torque back through the driveline; the efficiency divides in traction, multiplies on
    # overrun. A slipping clutch passes torque, not power.
    ratio = ratios[gear]
    eta = p.driveline_efficiency
    engine_torque_Nm = np.where(traction, wheel_torque_Nm / eta, wheel_torque_Nm * eta)
    engine_torque_Nm = np.divide(
        engine_torque_Nm, ratio, out=np.zeros_like(engine_torque_Nm), where=gear > 0
    )
    engine_torque_Nm += p.accessory_power_W / engine_speed_rad_s
    bmep_demand_Pa = engine_torque_Nm * (4.0 * math.pi / p.displacement_m3)
    full_load_Pa = np.interp(engine_speed_rad_s, p.full_load_speed_rad_s, p.full_load_bmep_Pa)
    fuel_cut_off = (gear > 0) & (bmep_demand_Pa <= p.motoring_bmep_Pa)
    bmep_Pa = np.clip(bmep_demand_Pa, p.motoring_bmep_Pa, full_load_Pa)

    if p.hybrid_engine_off:
        running = _hybrid_engine_on(
            t, standstill, traction, v, wheel_power_W, p, initial_battery_energy_J
        )
        off = ~running
        engine_speed_rad_s[off] = 0.0
        bmep_Pa[off] = 0.0
        gear[off] = 0
        fuel_cut_off[off] = False
    else:
        running = np.ones(v.shape, dtype=np.bool_)

    for array in (t, v, engine_speed_rad_s, bmep_Pa, running, gear, wheel_power_W, fuel_cut_off):
        array.flags.writeable = False
    return DriveTrace(
        time_s=t,
        vehicle_speed_m_s=v,
        engine_speed_rad_s=engine_speed_rad_s,
        bmep_Pa=bmep_Pa,
        engine_running=running,
        gear=gear,
        wheel_power_W=wheel_power_W,
        fuel_cut_off=fuel_cut_off,
    )


def _check_trace(t: FloatArray, v: FloatArray) -> None:
    if t.ndim != 1 or v.shape != t.shape:
        raise DataError(f"speed trace: time {t.shape} and speed {v.shape} must be equal 1-D")
    if t.size < 2:
        raise DataError("speed trace: needs at least 2 samples")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(v))):
        raise DataError("speed trace: time and speed must be finite")
    if np.any(np.diff(t) <= 0.0):
        raise DataError("speed trace: time must be strictly increasing")
    if np.any(v < 0.0):
        raise DataError("speed trace: speed must be >= 0")


def _schmitt(x: FloatArray, on_level: float, off_level: float) -> IntArray:
    """1 after x >= on_level until x < off_level, else 0; starts at 0. Vectorised."""
    event = np.where(x >= on_level, 1, np.where(x < off_level, 0, -1))
    index = np.where(event >= 0, np.arange(x.size), -1)
    last = np.maximum.accumulate(index)
    return np.where(last >= 0, event[np.maximum(last, 0)], 0).astype(np.int64)


def _hybrid_engine_on(
    t: FloatArray,
    standstill: BoolArray,
    traction: BoolArray,
    v: FloatArray,
    wheel_power_W: FloatArray,
    p: DrivelineParams,
    initial_energy_J: float | None,
) -> BoolArray:
    """Engine on/off state machine of the hybrid; the one per-sample loop of this module.

    Off: at standstill after `hybrid_stop_delay_s`; while braking (the rear machine
    regenerates, capped at its rating); in electric drive below the speed and wheel-power
    thresholds while the battery holds the energy. Once started the engine runs at least
    `hybrid_min_engine_on_s`. The battery is charged only by regeneration (conservative: no
    load-point shifting).
    """
    weight_s = np.gradient(t)  # trapezoidal weights: half the span to the neighbours
    weight_s[[0, -1]] *= 0.5
    moving = ~standstill
    regen = moving & ~traction
    electric = (
        moving
        & traction
        & (v < p.hybrid_electric_speed_max_m_s)
        & (wheel_power_W <= p.hybrid_electric_power_max_W)
    )
    gain_J = np.minimum(-wheel_power_W, p.hybrid_machine_power_max_W) * weight_s
    gain_J *= p.hybrid_regen_efficiency
    cost_J = wheel_power_W * weight_s / p.hybrid_electric_efficiency

    window_J = p.hybrid_energy_window_J
    energy_J = 0.5 * window_J if initial_energy_J is None else initial_energy_J
    energy_J = min(max(energy_J, 0.0), window_J)
    on = True
    on_since = stand_since = float(t[0])
    was_standing = False
    out = np.empty(t.size, dtype=np.bool_)
    for k, (tk, stand, rg, el, gain, cost) in enumerate(
        zip(
            t.tolist(),
            standstill.tolist(),
            regen.tolist(),
            electric.tolist(),
            gain_J.tolist(),
            cost_J.tolist(),
            strict=True,
        )
    ):
        spend = 0.0
        if stand:
            if not was_standing:
                stand_since = tk
            want_off = (not on) or tk - stand_since >= p.hybrid_stop_delay_s
        elif rg:
            energy_J = min(window_J, energy_J + gain)
            want_off = True
        elif el and energy_J >= cost:
            want_off, spend = True, cost
        else:
            want_off = False
        was_standing = stand
        if want_off and on and tk - on_since < p.hybrid_min_engine_on_s:
            want_off = False
        if want_off:
            on = False
            energy_J -= spend
        elif not on:
            on, on_since = True, tk
        out[k] = on
    return out


# --- validation of the [driveline] table -----------------------------------------------------


@dataclass(frozen=True)
class _Key:
    key: str  # as written in the vehicle file, unit suffix included
    field: str  # DrivelineParams field (SI)
    scale: float  # file unit -> SI
    lo: float
    hi: float
    lo_open: bool = False  # value must be > lo rather than >= lo
    kind: str = "float"  # "float", "bool", or a list: "increasing", "decreasing", "list"


_INF = math.inf
# Lower bounds are physical (a 1e-300 kg car is no car): a value below is a ConfigError.
_KEYS = (
    _Key("vehicle_mass_kg", "vehicle_mass_kg", 1.0, 100.0, 1e5),
    _Key("rotating_mass_factor", "rotating_mass_factor", 1.0, 1.0, 2.0),
    _Key("frontal_area_m2", "frontal_area_m2", 1.0, 0.1, 20.0),
    _Key("drag_coefficient", "drag_coefficient", 1.0, 0.05, 2.0),
    _Key("rolling_resistance_coefficient", "rolling_resistance_coefficient", 1.0, 0.0, 0.1),
    _Key("air_density_kg_m3", "air_density_kg_m3", 1.0, 0.5, 2.0),
    _Key("wheel_radius_m", "wheel_radius_m", 1.0, 0.1, 2.0),
    _Key("gear_ratios", "gear_ratios", 1.0, 0.1, 20.0, kind="decreasing"),
    _Key("final_drive_ratio", "final_drive_ratio", 1.0, 0.5, 20.0),
    _Key("driveline_efficiency", "driveline_efficiency", 1.0, 0.3, 1.0),
    _Key("displacement_cm3", "displacement_m3", CM3, 50.0, 1e5),
    _Key("idle_speed_rpm", "idle_speed_rad_s", RPM, 100.0, 5e3),
    _Key("max_engine_speed_rpm", "max_engine_speed_rad_s", RPM, 500.0, 2e4),
    _Key("full_load_speed_rpm", "full_load_speed_rad_s", RPM, 0.0, 2e4, kind="increasing"),
    _Key("full_load_bmep_bar", "full_load_bmep_Pa", BAR, 0.5, 60.0, kind="list"),
    _Key("motoring_bmep_bar", "motoring_bmep_Pa", BAR, -10.0, 0.0),
    _Key("upshift_speeds_kmh", "upshift_speeds_m_s", KMH, 0.0, 500.0, True, "increasing"),
    _Key("downshift_speeds_kmh", "downshift_speeds_m_s", KMH, 0.0, 500.0, True, "increasing"),
    _Key("clutch_launch_speed_rpm", "clutch_launch_speed_rad_s", RPM, 100.0, 2e4),
    _Key("clutch_disengage_speed_kmh", "clutch_disengage_speed_m_s", KMH, 0.0, 100.0),
    _Key("accessory_power_W", "accessory_power_W", 1.0, 0.0, 2e4),
    _Key("hybrid_engine_off", "hybrid_engine_off", 1.0, 0.0, 1.0, kind="bool"),
    _Key("hybrid_stop_delay_s", "hybrid_stop_delay_s", 1.0, 0.0, 3600.0),
    _Key("hybrid_electric_speed_max_kmh", "hybrid_electric_speed_max_m_s", KMH, 0.0, 300.0),
    _Key("hybrid_electric_power_max_W", "hybrid_electric_power_max_W", 1.0, 0.0, 1e6),
    _Key("hybrid_machine_power_max_W", "hybrid_machine_power_max_W", 1.0, 0.0, 1e6, True),
    _Key("hybrid_energy_window_Wh", "hybrid_energy_window_J", WH, 0.0, 1e6),
    _Key("hybrid_electric_efficiency", "hybrid_electric_efficiency", 1.0, 0.1, 1.0),
    _Key("hybrid_regen_efficiency", "hybrid_regen_efficiency", 1.0, 0.1, 1.0),
    _Key("hybrid_min_engine_on_s", "hybrid_min_engine_on_s", 1.0, 0.0, 3600.0),
)
_BY_KEY = {k.key: k for k in _KEYS}


def _parse(mapping: Mapping[str, object], where: str) -> DrivelineParams:
    if not isinstance(mapping, Mapping):
        raise ConfigError(f"{where}: expected a table, got {type(mapping).__name__}")
    problems: list[str] = []
    for name in mapping:
        if name not in _BY_KEY:
            near = difflib.get_close_matches(str(name), _BY_KEY, n=1)
            hint = f" (did you mean {near[0]}?)" if near else ""
            problems.append(f"{where}.{name}: unknown key{hint}")
    values: dict[str, object] = {}
    for spec in _KEYS:
        path = f"{where}.{spec.key}"
        if spec.key not in mapping:
            problems.append(f"{path}: missing")
            continue
        try:
            values[spec.field] = _value(mapping[spec.key], spec, path)
        except ValueError as exc:
            problems.append(str(exc))
    if problems:
        raise ConfigError("; ".join(problems))
    params = DrivelineParams(**values)  # type: ignore[arg-type]
    problems = _consistency(params, where)
    if problems:
        raise ConfigError("; ".join(problems))
    return params


def _value(raw: object, spec: _Key, path: str) -> object:
    if spec.kind == "bool":
        if not isinstance(raw, bool):
            raise ValueError(f"{path}: expected true or false, got {raw!r}")
        return raw
    if spec.kind == "float":
        return _number(raw, spec, path) * spec.scale
    if isinstance(raw, (str, bytes)) or not isinstance(raw, Sequence) or len(raw) == 0:
        raise ValueError(f"{path}: expected a non-empty list of numbers, got {raw!r}")
    xs = [_number(x, spec, f"{path}[{i}]") for i, x in enumerate(raw)]
    steps = np.diff(xs)
    if spec.kind == "increasing" and np.any(steps <= 0.0):
        raise ValueError(f"{path}: values must be strictly increasing, got {xs}")
    if spec.kind == "decreasing" and np.any(steps >= 0.0):
        raise ValueError(f"{path}: values must be strictly decreasing, got {xs}")
    return tuple(x * spec.scale for x in xs)


def _number(raw: object, spec: _Key, path: str) -> float:
    if isinstance(raw, bool) or not isinstance(raw, (int, float)):
        raise ValueError(f"{path}: expected a number, got {raw!r}")
    x = float(raw)
    if not math.isfinite(x):
        raise ValueError(f"{path}: {x!r} is not finite")
    below = x <= spec.lo if spec.lo_open else x < spec.lo
    if below or x > spec.hi:
        bracket = "(" if spec.lo_open else "["
        raise ValueError(f"{path}: {x:g} outside {bracket}{spec.lo:g}, {spec.hi:g}]")
    return x


def _consistency(p: DrivelineParams, where: str) -> list[str]:
    """Checks across keys; each names the key a user would change."""
    out: list[str] = []
    n_gears = len(p.gear_ratios)
    for key, got in (
        ("upshift_speeds_kmh", p.upshift_speeds_m_s),
        ("downshift_speeds_kmh", p.downshift_speeds_m_s),
    ):
        if len(got) != n_gears - 1:
            out.append(
                f"{where}.{key}: expected {n_gears - 1} values (one per gear boundary of "
                f"{n_gears} gears), got {len(got)}"
            )
    if len(p.full_load_bmep_Pa) != len(p.full_load_speed_rad_s):
        out.append(
            f"{where}.full_load_bmep_bar: expected {len(p.full_load_speed_rad_s)} values "
            f"(one per full_load_speed_rpm), got {len(p.full_load_bmep_Pa)}"
        )
    elif len(p.full_load_speed_rad_s) < 2:
        out.append(f"{where}.full_load_speed_rpm: expected at least 2 breakpoints")
    if p.max_engine_speed_rad_s <= p.idle_speed_rad_s:
        out.append(f"{where}.max_engine_speed_rpm: must exceed idle_speed_rpm")
    if out:
        return out
    rpm = 1.0 / RPM
    speeds = p.full_load_speed_rad_s
    if speeds[0] > p.idle_speed_rad_s or speeds[-1] < p.max_engine_speed_rad_s:
        out.append(
            f"{where}.full_load_speed_rpm: must span idle_speed_rpm to "
            f"max_engine_speed_rpm, got {speeds[0] * rpm:.0f}..{speeds[-1] * rpm:.0f}"
        )
    if not p.idle_speed_rad_s <= p.clutch_launch_speed_rad_s <= p.max_engine_speed_rad_s:
        out.append(f"{where}.clutch_launch_speed_rpm: must lie between idle and max engine speed")
    if p.hybrid_electric_power_max_W > p.hybrid_machine_power_max_W:
        out.append(f"{where}.hybrid_electric_power_max_W: exceeds hybrid_machine_power_max_W")
    rad_per_m = 1.0 / p.wheel_radius_m
    ratios = p.overall_ratios
    for b, (up, down) in enumerate(zip(p.upshift_speeds_m_s, p.downshift_speeds_m_s, strict=True)):
        if down >= up:
            out.append(
                f"{where}.downshift_speeds_kmh[{b}]: {down / KMH:g} km/h must be below "
                f"upshift_speeds_kmh[{b}] {up / KMH:g} km/h"
            )
        low = down * rad_per_m * ratios[b + 1]
        if low < p.idle_speed_rad_s:
            out.append(
                f"{where}.downshift_speeds_kmh[{b}]: {down / KMH:g} km/h leaves gear "
                f"{b + 2} at {low * rpm:.0f} rpm, below idle_speed_rpm"
            )
        high = up * rad_per_m * ratios[b]
        if high > p.max_engine_speed_rad_s:
            out.append(
                f"{where}.upshift_speeds_kmh[{b}]: {up / KMH:g} km/h takes gear {b + 1} "
                f"to {high * rpm:.0f} rpm, above max_engine_speed_rpm"
            )
    return out
