"""Measured tables -> one DataFrame in the generic column form, whatever the source looked like.

The generic form (the columns of the ``generic`` preset, units in the names):

========================== =========================================================
``time_s``                 seconds from the first row, increasing
``engine_speed_rpm``       crankshaft speed
``bmep_bar``               brake mean effective pressure (estimated by the OBD presets)
``vehicle_speed_kmh``      vehicle speed
``ambient_temp_degC``      ambient air temperature
``engine_running``         1 while the engine runs, else 0
``coolant_pump_duty_pct``  electric pump duty 0..100 (optional; absent: mechanical pump)
``fan_duty_pct``           radiator fan duty 0..100 (optional; absent: 0)
``coolant_engine_out_degC`` measured coolant temperature at the engine outlet (optional)
========================== =========================================================

Reference channels (optional, ``generic`` only): ``valve_bridge_degC`` (thermocouple in the
valve bridge), ``head_jacket_coolant_degC`` (thermocouple in the head-jacket coolant where it
stagnates), ``oil_temp_degC``. They and any other numeric column of a generic table are passed
through as read: never held across missing rows (a gap in a reference stays a gap) and never
sent on CAN. Unknown non-numeric columns are dropped without error.

Every table is checked by :func:`check_table` before it is used (import and calibration): times
and values must be finite and physically possible (:data:`PHYSICAL_RANGES`), times increasing.
What can be repaired is repaired and reported, one line per cause (``df.attrs["repairs"]`` and
a warning): a value outside its range is dropped, a row with one bad time (non-finite, or a
single step back or far ahead that the following rows do not confirm) is dropped, rows
repeating the time of the row before keep the last. What cannot is a one-line DataError: a
clock reset in the middle (two recordings in one file), too many rows out of order, fewer
than two distinct times.

A preset is a function ``(path, vehicle, options) -> DataFrame`` in :data:`PRESETS`. Column names
are matched after normalisation (case, spaces, units in brackets or parentheses, mis-decoded
degree signs are ignored) against a list of spellings that includes the misspellings found in
real files. A missing column is a :class:`~vtms_ecu.errors.DataError` naming it and the file.
"""

from __future__ import annotations

import logging
import re
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np
import pandas as pd

from vtms_ecu.errors import DataError
from vtms_ecu.safeio import open_regular
from vtms_ecu.vehicle import Vehicle

from .airflow import air_flow_from_load, bmep_from_air_flow
from .logformats import LOOKAHEAD, continues_from

__all__ = [
    "GENERIC_COLUMNS",
    "OPTIONAL_COLUMNS",
    "PHYSICAL_RANGES",
    "PRESETS",
    "REFERENCE_COLUMNS",
    "check_table",
    "read_recording",
]
_log = logging.getLogger(__name__)

GENERIC_COLUMNS = (
    "time_s",
    "engine_speed_rpm",
    "bmep_bar",
    "vehicle_speed_kmh",
    "ambient_temp_degC",
)
OPTIONAL_COLUMNS = (
    "engine_running",
    "coolant_pump_duty_pct",
    "fan_duty_pct",
    "coolant_engine_out_degC",
)
#: Measured temperatures of a bench to score or fit the model against (not model inputs).
REFERENCE_COLUMNS = ("valve_bridge_degC", "head_jacket_coolant_degC", "oil_temp_degC")
#: Below this engine speed the engine counts as stopped (starter speeds are ~200-300 rpm).
RUNNING_MIN_RPM = 400.0
#: carobd has no ambient sensor; its README gives 25-30 degC for the drives.
CAROBD_AMBIENT_DEGC = 27.0
#: A start is soaked when the first intake-air and coolant readings differ by at most this [K].
SOAK_MATCH_K = 4.0

RPM_TO_RAD_S = np.pi / 30
#: A stretch without rows longer than this [s] is a logging gap: values are not held across it.
MAX_GAP_S = 30.0
#: Overrun (fuel cut) needs the vehicle slowing at least this much [m/s2] with the pedal released.
OVERRUN_DECEL_M_S2 = 0.2
#: Window of the speed slope that decides it [s] (1 km/h speed resolution at ~1 Hz).
ACCEL_WINDOW_S = 6.0
#: Physically possible values per column, in the file's units: wider than any car on any road
#: (and inside the DBC ranges the import encodes to). Outside: a fault of the logger or file.
PHYSICAL_RANGES: dict[str, tuple[float, float]] = {
    "engine_speed_rpm": (0.0, 12_000.0),
    "bmep_bar": (-10.0, 40.0),
    "vehicle_speed_kmh": (0.0, 400.0),
    "ambient_temp_degC": (-50.0, 60.0),
    "engine_running": (0.0, 1.0),
    "coolant_pump_duty_pct": (0.0, 100.0),
    "fan_duty_pct": (0.0, 100.0),
    "coolant_engine_out_degC": (-50.0, 150.0),  # pressurised coolant boils near 130 degC
    "coolant_radiator_out_degC": (-50.0, 150.0),
    "oil_temp_degC": (-50.0, 200.0),
    # bench references: a valve-bridge thermocouple reads metal far above the coolant
    "valve_bridge_degC": (-50.0, 600.0),
    "head_jacket_coolant_degC": (-50.0, 200.0),
    # the OBD presets' raw columns, before BMEP is estimated from them
    "load_pct": (0.0, 100.0),
    "maf_g_s": (0.0, 2000.0),
    "intake_air_degC": (-50.0, 150.0),
    "pedal_pct": (0.0, 100.0),
}
#: A step in time_s longer than this is judged by the rows after it (one bad time, or a gap).
TIME_LEAP_S = 3600.0
#: More rows than this share out of order: the table is not in time order at all.
MAX_OUT_OF_ORDER_SHARE = 0.05


def check_table(df: pd.DataFrame, name: str | Path) -> pd.DataFrame:
    """The table with bad values and times repaired and reported, or a DataError (see the
    module docstring). Idempotent: a checked table comes back unchanged, with no repair."""
    repairs: list[str] = list(df.attrs.get("repairs", ()))
    df = df.copy()
    for column, (lo, hi) in PHYSICAL_RANGES.items():
        if column not in df.columns:
            continue
        values = pd.to_numeric(df[column], errors="coerce").to_numpy(float)
        bad = ~np.isnan(values) & ~((values >= lo) & (values <= hi))  # inf, 1e308, -3000 rpm
        if bad.any():
            worst = values[bad][np.argmax(np.abs(values[bad]))]
            repairs.append(
                f"{name}: {column}: {int(bad.sum())} value(s) outside [{lo:g}, {hi:g}] "
                f"dropped (e.g. {worst:g})"
            )
            df[column] = np.where(bad, np.nan, values)
    if "time_s" in df.columns:
        df = _check_times(df, name, repairs)
    for line in repairs[len(df.attrs.get("repairs", ())) :]:
        _log.warning("%s", line)
    df.attrs["repairs"] = repairs
    return df


def _check_times(df: pd.DataFrame, name: str | Path, repairs: list[str]) -> pd.DataFrame:
    t = pd.to_numeric(df["time_s"], errors="coerce").to_numpy(float)
    finite = np.isfinite(t)
    if (~finite & ~np.isnan(t)).any():
        repairs.append(
            f"{name}: time_s: {int((~finite & ~np.isnan(t)).sum())} row(s) not finite dropped"
        )
    df, t = df.loc[finite], t[finite]
    keep = np.ones(len(t), dtype=bool)
    causes = {"backwards": 0, "leap": 0}
    last: float | None = None
    for i, ti in enumerate(t.tolist()):
        if last is None or last <= ti <= last + TIME_LEAP_S:
            last = ti
            continue
        after = t[i + 1 : i + 1 + LOOKAHEAD].tolist()
        if continues_from(ti, last, after, TIME_LEAP_S):
            if ti < last:
                raise DataError(
                    f"{name}: time_s goes back from {last:g} s to {ti:g} s at data row {i + 1} "
                    "and carries on from there (a clock reset: two recordings in one file?); "
                    "split the file there"
                )
            last = ti  # a gap: the rows go on after it
        else:
            keep[i] = False
            causes["backwards" if ti < last else "leap"] += 1
    dropped = int((~keep).sum())
    if dropped > MAX_OUT_OF_ORDER_SHARE * len(t):
        raise DataError(
            f"{name}: time_s is not increasing: {dropped} of {len(t)} rows out of order"
        )
    for cause, n in causes.items():
        if n:
            repairs.append(f"{name}: time_s: {n} row(s) with one bad time ({cause}) dropped")
    df, t = df.loc[keep], t[keep]
    rows = len(df)
    repeated = np.concatenate((np.diff(t) == 0, [False]))  # the last of a run is kept
    if repeated.any():
        repairs.append(
            f"{name}: time_s: {int(repeated.sum())} row(s) repeat the time of the next; "
            "the last of each run kept"
        )
        df = df.loc[~repeated]
    if df["time_s"].nunique() < 2:
        raise DataError(f"{name}: time_s has fewer than two distinct times in {rows} rows")
    return df.reset_index(drop=True)


def _norm(name: str) -> str:
    name = re.sub(r"[\[(].*?[\])]", "", str(name))  # units in brackets or parentheses
    return re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_")


def _read_csv(path: Path) -> pd.DataFrame:
    repairs = []
    try:
        with open_regular(path) as f, warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", pd.errors.ParserWarning)
            # index_col=False: a trailing comma on every row must not make column 0 the index.
            df = pd.read_csv(
                f,
                skipinitialspace=True,
                index_col=False,
                encoding="utf-8",
                encoding_errors="replace",
            )
        if any(issubclass(w.category, pd.errors.ParserWarning) for w in caught):
            repairs.append(f"{path}: rows with more fields than the header: the extra dropped")
    except FileNotFoundError:
        raise DataError(f"{path}: no such file") from None
    except (OSError, ValueError, pd.errors.ParserError) as exc:
        reason = " ".join(str(exc).split())  # one line
        raise DataError(f"{path}: not a readable CSV table ({reason})") from exc
    df = df.loc[:, [c for c in df.columns if not str(c).startswith("Unnamed")]]
    if df.empty:
        raise DataError(f"{path}: the table has no rows")
    df.attrs["repairs"] = repairs
    return df


def _pick(
    df: pd.DataFrame, path: Path, wanted: Mapping[str, tuple[str, ...]], optional: tuple[str, ...]
) -> pd.DataFrame:
    """Columns renamed to the keys of ``wanted``, numeric; DataError naming what is missing."""
    by_norm = {_norm(c): c for c in df.columns}
    out: dict[str, pd.Series] = {}
    missing = []
    for key, spellings in wanted.items():
        found = next((by_norm[s] for s in spellings if s in by_norm), None)
        if found is None:
            if key not in optional:
                missing.append(f"{key} (header {' or '.join(repr(s) for s in spellings)})")
            continue
        col = df[found]
        if key != "clock":
            col = pd.to_numeric(col.astype(str).str.strip().replace("", "nan"), errors="coerce")
        out[key] = col
    if missing:
        raise DataError(
            f"{path}: missing column(s) {', '.join(missing)}; columns found: {list(df.columns)}"
        )
    picked = pd.DataFrame(out)
    picked.attrs = dict(df.attrs)
    return picked


def _hold(df: pd.DataFrame) -> pd.DataFrame:
    """Forward-fill sparse rows, but never across a logging gap (> MAX_GAP_S without a row).

    A value polled before a gap is not the value after it: one KIT trip resumes after 604 s
    with the coolant reading of before the gap (77 degC) until the PID is polled again (87).
    """
    if "time_s" not in df.columns:
        return df.ffill()
    t = df["time_s"].to_numpy(float)
    gap = np.zeros(len(t), dtype=bool)
    ok = np.isfinite(t)
    dt = np.diff(t[ok], prepend=t[ok][0]) if ok.any() else np.empty(0)
    gap[np.flatnonzero(ok)] = dt > MAX_GAP_S
    return df.groupby(np.cumsum(gap), sort=False).ffill()


def _finish(df: pd.DataFrame, path: Path, passthrough: tuple[str, ...] = ()) -> pd.DataFrame:
    """Check (:func:`check_table`), forward-fill sparse rows, drop the rows before every column
    has a value, times from the first row. ``passthrough`` columns are kept as read (not held)
    after the generic ones."""
    df = check_table(df, path)
    repairs = df.attrs["repairs"]
    held = [c for c in df.columns if c not in passthrough]
    df = pd.concat([_hold(df[held]), df[list(passthrough)]], axis=1)
    required = [c for c in GENERIC_COLUMNS if c in df.columns]
    df = df.dropna(subset=required).reset_index(drop=True)
    if len(df) < 2:
        raise DataError(f"{path}: fewer than two rows with all of {required}")
    df["time_s"] = df["time_s"] - df["time_s"].iloc[0]
    if "engine_running" not in df.columns:
        df["engine_running"] = (df["engine_speed_rpm"] >= RUNNING_MIN_RPM).astype(float)
    cols = [c for c in (*GENERIC_COLUMNS, *OPTIONAL_COLUMNS, *passthrough) if c in df.columns]
    out = df.loc[:, cols].reset_index(drop=True)
    out.attrs["repairs"] = repairs
    return out


def _generic(path: Path, vehicle: Vehicle | None, options: Mapping[str, float]) -> pd.DataFrame:
    names = (*GENERIC_COLUMNS, *OPTIONAL_COLUMNS, *REFERENCE_COLUMNS)
    wanted = {name: (_norm(name),) for name in names}
    raw = _read_csv(path)
    df = _pick(raw, path, wanted, (*OPTIONAL_COLUMNS, *REFERENCE_COLUMNS))
    known = {_norm(n) for n in names}
    for column in raw.columns:  # other numeric columns: passed through under their own name
        if _norm(column) not in known and str(column) not in df.columns:
            values = pd.to_numeric(raw[column], errors="coerce")
            if values.notna().any():
                df[str(column)] = values
    extra = tuple(c for c in df.columns if c not in (*GENERIC_COLUMNS, *OPTIONAL_COLUMNS))
    return _finish(df, path, extra)


def _bmep_bar(
    mdot_air_kg_s: np.ndarray, rpm: np.ndarray, vehicle: Vehicle, options: Mapping[str, float]
) -> np.ndarray:
    lam = options.get("excess_air_ratio")
    bmep_Pa = bmep_from_air_flow(mdot_air_kg_s, rpm * RPM_TO_RAD_S, vehicle, lam)
    bmep_Pa = np.where(rpm >= RUNNING_MIN_RPM, bmep_Pa, 0.0)
    return bmep_Pa / 1e5


def _need_vehicle(vehicle: Vehicle | None, preset: str) -> Vehicle:
    if vehicle is None:
        raise DataError(f"preset {preset} needs a vehicle file to estimate BMEP from air flow")
    return vehicle


def _carobd(path: Path, vehicle: Vehicle | None, options: Mapping[str, float]) -> pd.DataFrame:
    """carOBD (Toyota Etios, ~1 Hz): run time in s, calculated load, no ambient sensor.

    Several rows share one run-time stamp (1-2 s resolution): the last row of a stamp is kept.
    Ambient is ``options['ambient_degC']`` when given; else, for a soaked start (the first
    intake-air and coolant readings within SOAK_MATCH_K of each other: the car stood long
    enough for both to reach the air around it), the intake air temperature at key-on, the
    usual estimate of an engine controller without an ambient sensor; else 27 degC, the
    middle of the data set's stated 25-30 degC.
    """
    v = _need_vehicle(vehicle, "carobd")
    wanted = {
        "time_s": ("engine_run_tine", "engine_run_time", "run_time"),
        "engine_speed_rpm": ("engine_rpm",),
        "vehicle_speed_kmh": ("vehicle_speed",),
        "load_pct": ("engine_load", "calculated_engine_load"),
        "coolant_engine_out_degC": ("coolant_temperature", "engine_coolant_temperature"),
        "intake_air_degC": ("intake_air_temp", "intake_air_temperature"),
    }
    df = _pick(_read_csv(path), path, wanted, ("coolant_engine_out_degC", "intake_air_degC"))
    df = check_table(df, path)  # before BMEP is estimated from the raw values
    df = _hold(df).dropna(subset=["time_s", "engine_speed_rpm", "load_pct"])
    rpm = df["engine_speed_rpm"].to_numpy(float)
    mdot = air_flow_from_load(df["load_pct"].to_numpy(float) / 100, rpm * RPM_TO_RAD_S, v)
    df["bmep_bar"] = _bmep_bar(mdot, rpm, v, options)
    df["ambient_temp_degC"] = float(options.get("ambient_degC", _soak_ambient_degC(df)))
    return _finish(df, path)


def _soak_ambient_degC(df: pd.DataFrame) -> float:
    """Ambient from the key-on readings of a soaked start (see :func:`_carobd`), else 27 degC."""
    cols = ["intake_air_degC", "coolant_engine_out_degC"]
    if not set(cols) <= set(df.columns):
        return CAROBD_AMBIENT_DEGC
    first = df[cols].dropna().head(1)
    if first.empty:
        return CAROBD_AMBIENT_DEGC
    air, coolant = first.iloc[0]
    return float(air) if abs(air - coolant) <= SOAK_MATCH_K else CAROBD_AMBIENT_DEGC


def _clock_to_s(clock: pd.Series, path: Path) -> pd.Series:
    parts = clock.astype(str).str.strip().str.extract(r"^(\d{1,2}):(\d{2}):(\d{2}(?:\.\d*)?)$")
    if parts.isna().any(axis=None):
        bad = clock[parts.isna().any(axis=1)].iloc[0]
        raise DataError(f"{path}: time {bad!r} is not HH:MM:SS.fff")
    s = parts[0].astype(float) * 3600 + parts[1].astype(float) * 60 + parts[2].astype(float)
    # A drive past midnight: the clock wraps; unwrap by whole days.
    wraps = (s.diff() < -12 * 3600).cumsum()
    return s + wraps * 86400.0


def _acceleration_m_s2(time_s: pd.Series, speed_kmh: pd.Series) -> np.ndarray:
    """Vehicle acceleration, the speed's slope over a centred window of ACCEL_WINDOW_S."""
    t = time_s.to_numpy(float)
    v = speed_kmh.to_numpy(float) / 3.6
    ok = np.isfinite(t) & np.isfinite(v)
    if ok.sum() < 2:
        return np.zeros(len(t))
    half = ACCEL_WINDOW_S / 2
    tv, vv = t[ok], v[ok]
    ahead = np.interp(t + half, tv, vv)
    behind = np.interp(t - half, tv, vv)
    return (ahead - behind) / ACCEL_WINDOW_S


def _kit_seat_leon(
    path: Path, vehicle: Vehicle | None, options: Mapping[str, float]
) -> pd.DataFrame:
    """KIT Seat Leon (diesel, one freshly polled PID per row): clock time, mass air flow.

    Fuel is cut (motoring BMEP) in overrun: the accelerator pedal at its released minimum, the
    engine above 1.3 x its lowest running speed in the file, and the vehicle slowing by at least
    :data:`OVERRUN_DECEL_M_S2`. A released pedal alone is not overrun: the recordings hold
    130 km/h with 150-200 kPa of boost and the pedal released for minutes (cruise control),
    25-40 % of a motorway trip; coasting in gear slows the car by 0.3-0.6 m/s2 on the flat.
    """
    v = _need_vehicle(vehicle, "kit-seat-leon")
    wanted = {
        "clock": ("time",),
        "engine_speed_rpm": ("engine_rpm",),
        "vehicle_speed_kmh": ("vehicle_speed_sensor", "vehicle_speed"),
        "maf_g_s": ("air_flow_rate_from_mass_flow_sensor", "mass_air_flow"),
        "ambient_temp_degC": ("ambient_air_temperature",),
        "coolant_engine_out_degC": ("engine_coolant_temperature",),
        "pedal_pct": ("accelerator_pedal_position_d",),
    }
    df = _pick(_read_csv(path), path, wanted, ("coolant_engine_out_degC", "pedal_pct"))
    df["time_s"] = _clock_to_s(df.pop("clock"), path)
    df = check_table(df, path)  # before BMEP is estimated from the raw values
    df = _hold(df).dropna(subset=["engine_speed_rpm", "maf_g_s"])
    rpm = df["engine_speed_rpm"].to_numpy(float)
    bmep = _bmep_bar(df["maf_g_s"].to_numpy(float) / 1e3, rpm, v, options)
    if "pedal_pct" in df.columns and df["pedal_pct"].notna().any():
        running = rpm >= RUNNING_MIN_RPM
        idle_rpm = np.percentile(rpm[running], 5) if running.any() else 0.0
        released = df["pedal_pct"].to_numpy(float) <= np.nanmin(df["pedal_pct"]) + 0.5
        slowing = _acceleration_m_s2(df["time_s"], df["vehicle_speed_kmh"]) <= -OVERRUN_DECEL_M_S2
        overrun = released & (rpm > 1.3 * idle_rpm) & running & slowing
        bmep = np.where(overrun, v.thermal.heat_input.motoring_bmep_Pa / 1e5, bmep)
    df["bmep_bar"] = bmep
    return _finish(df, path)


Preset = Callable[[Path, "Vehicle | None", Mapping[str, float]], pd.DataFrame]

#: Preset name -> reader; the CLI's --preset choices.
PRESETS: dict[str, Preset] = {
    "generic": _generic,
    "carobd": _carobd,
    "kit-seat-leon": _kit_seat_leon,
}


def read_recording(
    path: str | Path,
    preset: str = "generic",
    vehicle: Vehicle | None = None,
    **options: float,
) -> pd.DataFrame:
    """Read a measured table into the generic column form (see the module docstring).

    ``vehicle`` is needed by the OBD presets (BMEP from air flow, :mod:`.airflow`). Options:
    ``ambient_degC`` (carobd, default 27), ``excess_air_ratio`` (lambda; default 1 petrol,
    2 diesel). Raises DataError for an unreadable file, missing columns or no usable rows.
    """
    try:
        reader = PRESETS[preset]
    except KeyError:
        raise DataError(f"unknown preset {preset!r} (choose from {sorted(PRESETS)})") from None
    return reader(Path(path), vehicle, options)
