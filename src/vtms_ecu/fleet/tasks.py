"""The per-recording work of a fleet job: a plain function, the same with or without Dask.

A task is `task(spec: RecordingSpec) -> (ticks: DataFrame, summary: dict)`: one row per publish
tick with `time_s` and the signals by their DBC names, and a small summary. The fleet runner
calls it on a worker; a single-recording run calls the very same function, which is why fleet
results equal single-recording results bit for bit.

Tasks by name (`TASKS`); a job may also name any importable `module:function` of that shape.

    model   the thermal model driven by the recording's measured inputs (a table read by an
            import preset of `vtms_ecu.recordings`: generic, carobd, kit-seat-leon), compared
            with the measured coolant temperature where present
    replay  the service itself (`vtms_ecu.replay` on the ServiceCore the daemon runs): a CAN
            log (preset `can`, any python-can format), or a table turned into the DBC's input
            frames with E2E first; the results of `vtms-ecu replay`, with qualifiers,
            ServiceMode and FaultFlags
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np

from vtms_ecu.canio.faults import FaultFlag, ServiceMode
from vtms_ecu.errors import DataError
from vtms_ecu.fleet.spec import RecordingSpec
from vtms_ecu.vehicle import Vehicle, load_vehicle

if TYPE_CHECKING:
    import pandas as pd

Task = Callable[[RecordingSpec], "tuple[pd.DataFrame, dict[str, object]]"]

ZERO_DEGC_K = 273.15
RPM = math.pi / 30.0  # rad/s per rpm
KMH = 1.0 / 3.6  # m/s per km/h
WARM_DEGC = 80.0  # the warm-up time is the time to reach this coolant temperature

# Output columns, named as the DBC names the signals (the replay results use the same names).
MEASURED = "CoolantTempEngineOut"
MODEL = "CoolantTempEngineOutModel"
OUTPUTS = ("StagnantCoolantTemp", "ValveBridgeTemp", MODEL, "OilTempModel")

TASKS: dict[str, str] = {
    "model": "vtms_ecu.fleet.tasks:model_task",
    "replay": "vtms_ecu.fleet.tasks:replay_task",
}


def resolve_task(name: str) -> Task:
    """A task by registry name or `module:function`."""
    ref = TASKS.get(name, name)
    module, sep, func = ref.partition(":")
    if not sep:
        raise DataError(f"task {name!r}: not one of {', '.join(TASKS)} nor module:function")
    return getattr(importlib.import_module(module), func)  # type: ignore[no-any-return]


@lru_cache(maxsize=16)
def cached_vehicle(path: str | None) -> Vehicle:
    """Vehicle files are read once per worker process, not once per recording."""
    return load_vehicle(path)


def model_task(spec: RecordingSpec) -> tuple[pd.DataFrame, dict[str, object]]:
    """The model over one recording's measured inputs; the measured coolant where present."""
    from vtms_ecu.model.network import Model, State
    from vtms_ecu.model.simulate import simulate
    from vtms_ecu.recordings import PRESETS, read_recording

    if spec.preset not in PRESETS:
        raise DataError(
            f"{spec.path}: the model task reads measured tables (presets {', '.join(PRESETS)}); "
            f"preset {spec.preset!r} needs the replay task"
        )
    vehicle = cached_vehicle(spec.vehicle)
    table = read_recording(spec.path, spec.preset, vehicle)
    trace = trace_from_table(table)
    initial = State.uniform(initial_temp_K(table))
    result = simulate(Model(vehicle.thermal), trace, vehicle.dt_s, initial)
    ticks = ticks_frame(table, result)
    return ticks, summarize_ticks(ticks)


@lru_cache(maxsize=1)
def cached_database():  # type: ignore[no-untyped-def]
    from vtms_ecu.canio.dbc import load_database

    return load_database()


def replay_task(spec: RecordingSpec) -> tuple[pd.DataFrame, dict[str, object]]:
    """One recording through the service core, exactly as `vtms-ecu replay` runs it."""
    from vtms_ecu.recordings import PRESETS, read_recording, table_frames
    from vtms_ecu.replay import replay, replay_frames
    from vtms_ecu.service.core import ServiceCore

    vehicle = cached_vehicle(spec.vehicle)
    db = cached_database()
    core = ServiceCore(db, vehicle)
    if spec.preset == "can":
        result = replay([spec.path], core)
    elif spec.preset in PRESETS:
        result = replay_frames(
            table_frames(read_recording(spec.path, spec.preset, vehicle), db), core
        )
    else:
        raise DataError(f"{spec.path}: unknown preset {spec.preset!r} (can, {', '.join(PRESETS)})")
    if not len(result.table):
        raise DataError(f"{spec.path}: no publish tick (no input frame of the DBC in the log)")
    summary = summarize_ticks(result.table)
    summary["frames_used"] = result.counters.get("rx.used", 0)
    summary["frames_rejected"] = result.counters.get("rx.rejected", 0)
    summary["read_skipped"] = sum(result.read.skipped.values())
    summary["read_problems"] = " | ".join(result.read.problems[:3])
    return result.table, summary


def trace_from_table(table: pd.DataFrame):  # type: ignore[no-untyped-def]
    """Generic columns (units of the table) into the model's SI trace."""
    from vtms_ecu.model.simulate import Trace

    n = len(table)
    speed = table["engine_speed_rpm"].to_numpy() * RPM
    running = (
        table["engine_running"].to_numpy() > 0.5
        if "engine_running" in table
        else speed > 100.0 * RPM
    )
    pump = (
        table["coolant_pump_duty_pct"].to_numpy() / 100.0
        if "coolant_pump_duty_pct" in table
        else None
    )
    fan = table["fan_duty_pct"].to_numpy() / 100.0 if "fan_duty_pct" in table else None
    return Trace(
        time_s=table["time_s"].to_numpy(dtype=np.float64),
        engine_speed_rad_s=speed,
        bmep_Pa=table["bmep_bar"].to_numpy() * 1e5,
        vehicle_speed_m_s=table["vehicle_speed_kmh"].to_numpy() * KMH,
        engine_running=running if len(running) == n else np.ones(n, dtype=bool),
        temp_ambient_K=table["ambient_temp_degC"].to_numpy() + ZERO_DEGC_K,
        coolant_pump_duty=pump,
        fan_duty=fan,
    )


def initial_temp_K(table: pd.DataFrame) -> float:
    """Every node starts at the first measured coolant temperature, else at ambient."""
    if "coolant_engine_out_degC" in table:
        measured = table["coolant_engine_out_degC"].dropna()
        if len(measured):
            return float(measured.iloc[0]) + ZERO_DEGC_K
    return float(table["ambient_temp_degC"].iloc[0]) + ZERO_DEGC_K


def ticks_frame(table: pd.DataFrame, result) -> pd.DataFrame:  # type: ignore[no-untyped-def]
    """One row per model step (the publish tick): inputs, outputs, measured coolant."""
    import pandas as pd

    from vtms_ecu.model.params import ENGINE_OUTLET, HEAD_JACKET, OIL, VALVE_BRIDGE

    t = result.time_s
    src_t = table["time_s"].to_numpy()
    cols: dict[str, np.ndarray] = {"time_s": t}
    for name, column in (
        ("EngineSpeed", "engine_speed_rpm"),
        ("BMEP", "bmep_bar"),
        ("VehicleSpeed", "vehicle_speed_kmh"),
        ("AmbientTemp", "ambient_temp_degC"),
    ):
        cols[name] = np.interp(t, src_t, table[column].to_numpy())
    if "coolant_engine_out_degC" in table:
        m = table[["time_s", "coolant_engine_out_degC"]].dropna()
        cols[MEASURED] = np.interp(t, m["time_s"].to_numpy(), m.iloc[:, 1].to_numpy())
    else:
        cols[MEASURED] = np.full(len(t), np.nan)
    temps = result.temps_K - ZERO_DEGC_K
    for name, node in zip(OUTPUTS, (HEAD_JACKET, VALVE_BRIDGE, ENGINE_OUTLET, OIL), strict=True):
        cols[name] = temps[:, node]
    cols["ThermostatOpening"] = result.opening
    return pd.DataFrame(cols)


def summarize_ticks(ticks: pd.DataFrame) -> dict[str, object]:
    """Figures of one recording from its ticks; works for model and replay results alike."""
    t = ticks["time_s"].to_numpy()
    out: dict[str, object] = {
        "duration_s": float(t[-1] - t[0]) if len(t) else 0.0,
        "ticks": len(ticks),
        "ambient_mean_degC": _mean(ticks.get("AmbientTemp")),
    }
    if MEASURED in ticks and MODEL in ticks:
        err = (ticks[MODEL] - ticks[MEASURED]).to_numpy(dtype=np.float64)
        err = err[np.isfinite(err)]
        out["rmse_K"] = float(np.sqrt(np.mean(err**2))) if err.size else None
        out["mae_K"] = float(np.mean(np.abs(err))) if err.size else None
        out["max_abs_K"] = float(np.max(np.abs(err))) if err.size else None
    for name, column in (("warmup_measured_s", MEASURED), ("warmup_model_s", MODEL)):
        out[name] = warmup_time_s(t, ticks[column].to_numpy()) if column in ticks else None
    if "FaultFlags" in ticks:
        seen = int(np.bitwise_or.reduce(ticks["FaultFlags"].to_numpy(dtype=np.int64), initial=0))
        out["faults"] = ";".join(f.name or "" for f in FaultFlag if seen & f)
    else:
        out["faults"] = ""
    if "ServiceMode" in ticks:
        modes = sorted(set(ticks["ServiceMode"].astype(int).tolist()))
        out["modes"] = ";".join(
            ServiceMode(m).name for m in modes if m in ServiceMode._value2member_map_
        )
    return out


def warmup_time_s(time_s: np.ndarray, temp_degC: np.ndarray) -> float | None:
    """Seconds from the start until the temperature first reaches WARM_DEGC (None: never)."""
    reached = np.flatnonzero(np.asarray(temp_degC, dtype=np.float64) >= WARM_DEGC)
    if not reached.size or len(time_s) == 0:
        return None
    return float(time_s[reached[0]] - time_s[0])


def _mean(values: pd.Series | None) -> float | None:
    if values is None:
        return None
    v = values.to_numpy(dtype=np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else None
