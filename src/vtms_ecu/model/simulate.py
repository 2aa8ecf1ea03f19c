"""Offline simulation: drive the network through a trace of boundary signals.

Pure: arrays in, arrays out. The inputs of each step are sampled at the middle of the step
(linear interpolation for continuous signals, the last sample for the engine-running flag),
so that results hardly depend on dt.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vtms_ecu.model.driver import DriveTrace
from vtms_ecu.model.linalg import FloatArray
from vtms_ecu.model.network import Inputs, Model, State
from vtms_ecu.model.params import ENGINE_OUTLET, HEAD_JACKET, NODES, OIL, VALVE_BRIDGE

# Per-step channels recorded besides the node temperatures, in StepInfo's field order.
FLOW_CHANNELS = (
    "mdot_coolant_kg_s",
    "mdot_radiator_kg_s",
    "mdot_bypass_kg_s",
    "mdot_heater_kg_s",
    "mdot_oil_kg_s",
    "mdot_air_kg_s",
    "fan_duty",
    "fuel_power_W",
    "wall_heat_W",
    "friction_heat_W",
    "radiator_heat_W",
    "ambient_heat_W",
)


@dataclass(frozen=True)
class Trace:
    """Boundary signals over time, SI units; ambient may vary along the trace."""

    time_s: FloatArray
    engine_speed_rad_s: FloatArray
    bmep_Pa: FloatArray
    vehicle_speed_m_s: FloatArray
    engine_running: np.ndarray
    temp_ambient_K: FloatArray
    coolant_pump_duty: FloatArray | None = None  # NaN where not commanded
    fan_duty: FloatArray | None = None  # NaN where the thermostatic switch decides

    @classmethod
    def from_drive(cls, d: DriveTrace, temp_ambient_K: float) -> Trace:
        """The boundary signals of a driven speed trace at a constant ambient."""
        return cls(
            time_s=d.time_s,
            engine_speed_rad_s=d.engine_speed_rad_s,
            bmep_Pa=d.bmep_Pa,
            vehicle_speed_m_s=d.vehicle_speed_m_s,
            engine_running=d.engine_running,
            temp_ambient_K=np.full(len(d.time_s), temp_ambient_K),
        )

    def __post_init__(self) -> None:
        n = len(self.time_s)
        for name in (
            "engine_speed_rad_s",
            "bmep_Pa",
            "vehicle_speed_m_s",
            "engine_running",
            "temp_ambient_K",
        ):
            if len(getattr(self, name)) != n:
                raise ValueError(
                    f"trace: {name} has {len(getattr(self, name))} samples, time_s has {n}"
                )
        if n < 2 or np.any(np.diff(self.time_s) <= 0):
            raise ValueError("trace: time_s needs at least two strictly increasing samples")


@dataclass(frozen=True)
class Result:
    """Per-step records; `time_s[k]` is the end of step k, row 0 the initial state."""

    time_s: FloatArray
    temps_K: FloatArray  # (steps + 1, nodes)
    opening: FloatArray
    pellet_K: FloatArray
    channels: dict[str, FloatArray]  # FLOW_CHANNELS, per step (row 0 repeats step 1)
    heat_in_J: FloatArray  # cumulative
    rejected_J: FloatArray
    stored_J: FloatArray
    final_state: State
    dt_s: float

    def node(self, name: str) -> FloatArray:
        return self.temps_K[:, NODES.index(name)]


def constant_ambient(time_s: FloatArray, temp_K: float) -> FloatArray:
    return np.full(len(time_s), float(temp_K))


def simulate(model: Model, trace: Trace, dt_s: float, initial: State | None = None) -> Result:
    """Run the model over the whole trace with a fixed step."""
    if not (dt_s > 0 and math.isfinite(dt_s)):
        raise ValueError(f"dt_s must be a positive number, got {dt_s!r}")
    t0, t_end = float(trace.time_s[0]), float(trace.time_s[-1])
    steps = max(1, round((t_end - t0) / dt_s))
    mid = t0 + (np.arange(steps) + 0.5) * dt_s
    speed = np.interp(mid, trace.time_s, trace.engine_speed_rad_s)
    bmep = np.interp(mid, trace.time_s, trace.bmep_Pa)
    vspeed = np.interp(mid, trace.time_s, trace.vehicle_speed_m_s)
    amb = np.interp(mid, trace.time_s, trace.temp_ambient_K)
    last = np.clip(np.searchsorted(trace.time_s, mid, side="right") - 1, 0, len(trace.time_s) - 1)
    running = np.asarray(trace.engine_running, dtype=bool)[last]
    pump = _held(trace.coolant_pump_duty, last, steps)
    fan = _held(trace.fan_duty, last, steps)

    state = initial if initial is not None else State.uniform(float(trace.temp_ambient_K[0]))
    # Per step only list appends; the arrays are made once at the end (same values).
    xs = [state.x]
    pellets = [state.pellet_K]
    openings = [state.opening]
    infos = []
    speed_l, bmep_l, vspeed_l, amb_l, run_l = (
        a.tolist() for a in (speed, bmep, vspeed, amb, running)
    )
    step = model.step
    for k in range(steps):
        inputs = Inputs(speed_l[k], bmep_l[k], vspeed_l[k], amb_l[k], run_l[k], pump[k], fan[k])
        state, info = step(state, inputs, dt_s)
        xs.append(state.x)
        pellets.append(state.pellet_K)
        openings.append(state.opening)
        infos.append(info)
    temps = np.array(xs)[:, : len(NODES)]
    opening = np.array(openings)
    pellet = np.array(pellets)
    # StepInfo's fields: FLOW_CHANNELS first, then heat_in_J, rejected_J, stored_J.
    per_step = np.array(infos, dtype=np.float64)
    chans = per_step[:, : len(FLOW_CHANNELS)]
    energy = per_step[:, len(FLOW_CHANNELS) : len(FLOW_CHANNELS) + 3]
    chans = np.vstack([chans[:1], chans])
    cumulative = np.vstack([np.zeros((1, 3)), np.cumsum(energy, axis=0)])
    return Result(
        time_s=t0 + np.arange(steps + 1, dtype=np.float64) * dt_s,
        temps_K=temps,
        opening=opening,
        pellet_K=pellet,
        channels={name: chans[:, i] for i, name in enumerate(FLOW_CHANNELS)},
        heat_in_J=cumulative[:, 0],
        rejected_J=cumulative[:, 1],
        stored_J=cumulative[:, 2],
        final_state=state,
        dt_s=dt_s,
    )


def _held(values: FloatArray | None, last: np.ndarray, steps: int) -> list[float | None]:
    if values is None:
        return [None] * steps
    held = np.asarray(values, dtype=np.float64)[last]
    return [None if math.isnan(v) else v for v in held.tolist()]


def summarize(result: Result) -> dict[str, float | None]:
    """The headline figures of a run, in the units engineers quote them."""
    heat_in = float(result.heat_in_J[-1])
    stored = float(result.stored_J[-1])
    rejected = float(result.rejected_J[-1])
    opened = np.flatnonzero(result.opening > 1e-3)
    return {
        "duration_s": float(result.time_s[-1] - result.time_s[0]),
        "dt_s": result.dt_s,
        "heat_input_MJ": heat_in / 1e6,
        "stored_MJ": stored / 1e6,
        "rejected_MJ": rejected / 1e6,
        "stored_fraction": stored / heat_in if heat_in > 0 else None,
        "rejected_fraction": rejected / heat_in if heat_in > 0 else None,
        "energy_balance_error_J": heat_in - stored - rejected,
        "thermostat_open_s": float(result.time_s[opened[0]] - result.time_s[0])
        if opened.size
        else None,
        "coolant_engine_out_end_degC": float(result.temps_K[-1, ENGINE_OUTLET]) - 273.15,
        "stagnant_coolant_peak_degC": float(result.temps_K[:, HEAD_JACKET].max()) - 273.15,
        "valve_bridge_peak_degC": float(result.temps_K[:, VALVE_BRIDGE].max()) - 273.15,
        "oil_end_degC": float(result.temps_K[-1, OIL]) - 273.15,
    }
