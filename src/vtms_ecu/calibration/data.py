"""Measured recordings for calibration: boundary signals plus measured temperature channels.

A recording is read from a table in the `generic` columns (CSV or Parquet):

    time_s, engine_speed_rpm, bmep_bar, vehicle_speed_kmh, ambient_temp_degC
    optional: engine_running, coolant_pump_duty_pct, fan_duty_pct
    measured: coolant_engine_out_degC, coolant_radiator_out_degC, oil_temp_degC
    reference (test bed): valve_bridge_degC, head_jacket_coolant_degC; any other `*_degC`
              column through a channel map (column -> model node)

Units are converted to SI here, once (STYLE.md 2). Other import presets (OBD logs, CAN logs
decoded with the DBC) produce the same columns through `vtms_ecu.replay` when it is available.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vtms_ecu.errors import DataError
from vtms_ecu.model.linalg import FloatArray
from vtms_ecu.model.simulate import Trace
from vtms_ecu.recordings.tables import MAX_GAP_S, check_table

ZERO_DEGC_K = 273.15
RPM = 2.0 * np.pi / 60.0
KMH = 1.0 / 3.6

REQUIRED = ("time_s", "engine_speed_rpm", "bmep_bar", "vehicle_speed_kmh", "ambient_temp_degC")
OPTIONAL = ("engine_running", "coolant_pump_duty_pct", "fan_duty_pct")

# Measured channel -> model node it is compared with.
CHANNELS: dict[str, str] = {
    "coolant_engine_out_degC": "engine_outlet",
    "coolant_radiator_out_degC": "radiator",
    "oil_temp_degC": "oil",
    "valve_bridge_degC": "valve_bridge",  # thermocouple in the exhaust valve bridge
    "head_jacket_coolant_degC": "head_jacket",  # thermocouple in the head jacket's coolant
}


@dataclass(frozen=True)
class Recording:
    """One measured trip: the model's boundary signals and the measured channels [K]."""

    name: str
    trace: Trace
    measured_K: dict[str, FloatArray]  # channel -> values at trace.time_s (NaN: missing)
    signals: dict[str, FloatArray] = field(default_factory=dict)  # every numeric column

    @property
    def duration_s(self) -> float:
        return float(self.trace.time_s[-1] - self.trace.time_s[0])

    @property
    def initial_K(self) -> float:
        """Soak temperature: the first valid engine-out coolant reading (else ambient)."""
        m = self.measured_K.get("coolant_engine_out_degC")
        if m is not None:
            ok = np.flatnonzero(np.isfinite(m))
            if ok.size:
                return float(m[ok[0]])
        return float(self.trace.temp_ambient_K[0])

    def window(self, t0_s: float, t1_s: float, name: str | None = None) -> Recording:
        """The part of the recording between two times (relative to its start)."""
        t = self.trace.time_s - self.trace.time_s[0]
        sel = (t >= t0_s) & (t <= t1_s)
        if sel.sum() < 2:
            raise DataError(f"{self.name}: window {t0_s}..{t1_s} s holds fewer than 2 samples")
        tr = self.trace
        trace = Trace(
            time_s=tr.time_s[sel],
            engine_speed_rad_s=tr.engine_speed_rad_s[sel],
            bmep_Pa=tr.bmep_Pa[sel],
            vehicle_speed_m_s=tr.vehicle_speed_m_s[sel],
            engine_running=tr.engine_running[sel],
            temp_ambient_K=tr.temp_ambient_K[sel],
            coolant_pump_duty=None if tr.coolant_pump_duty is None else tr.coolant_pump_duty[sel],
            fan_duty=None if tr.fan_duty is None else tr.fan_duty[sel],
        )
        return Recording(
            name or f"{self.name}[{t0_s:g}-{t1_s:g}s]",
            trace,
            {k: v[sel] for k, v in self.measured_K.items()},
            {k: v[sel] for k, v in self.signals.items()},
        )


#: A stretch without samples longer than MAX_GAP_S is a logging gap: the inputs in it are unknown.
#: Pieces shorter than this [s] between gaps are dropped (too short to compare a warm-up).
MIN_PIECE_S = 60.0
#: A piece after a gap starts this much later [s]: loggers that hold the last values repeat
#: the readings of before the gap until each value is polled again (about 1 s in the KIT logs).
RESUME_SETTLE_S = 5.0


def split_at_gaps(
    rec: Recording, max_gap_s: float = MAX_GAP_S, min_piece_s: float = MIN_PIECE_S
) -> list[Recording]:
    """The recording cut at its logging gaps, each piece starting from its own soak state.

    Across a gap the model would run on interpolated inputs while the engine did something
    else (one KIT trip has 604 s without a row while the coolant rose from 77 to 87 degC), so
    the pieces are compared separately, each after RESUME_SETTLE_S. A recording without gaps
    comes back unchanged.
    """
    t = rec.trace.time_s - rec.trace.time_s[0]
    cuts = np.flatnonzero(np.diff(t) > max_gap_s)
    if cuts.size == 0:
        return [rec]
    starts = [0, *(cuts + 1)]
    ends = [*cuts, len(t) - 1]
    pieces = []
    for a, b in zip(starts, ends, strict=True):
        t0, t1 = float(t[a]) + (RESUME_SETTLE_S if a else 0.0), float(t[b])
        if t1 - t0 >= min_piece_s:
            pieces.append(rec.window(t0, t1, f"{rec.name}[{t0:.0f}-{t1:.0f}s]"))
    return pieces


def recording_from_frame(
    df: Any, name: str, channel_map: Mapping[str, str] | None = None
) -> Recording:
    """A recording from a pandas DataFrame in the generic columns.

    `channel_map` (column -> node) names further measured columns; each must be in the table.
    """
    missing = [c for c in REQUIRED if c not in df.columns]
    if missing:
        raise DataError(f"{name}: missing column(s) {', '.join(missing)}")
    absent = [c for c in (channel_map or {}) if c not in df.columns]
    if absent:
        raise DataError(f"{name}: no column {', '.join(absent)} (of --channel-map)")
    if not any(c in df.columns for c in CHANNELS):
        raise DataError(f"{name}: no measured channel (one of {', '.join(CHANNELS)})")
    df = check_table(df, name)  # finite, physically possible, increasing; repairs reported
    cols: dict[str, FloatArray] = {}
    for c in df.columns:
        try:
            cols[str(c)] = np.asarray(df[c], dtype=np.float64)
        except (TypeError, ValueError):
            continue  # text columns are not signals
    t = cols["time_s"]
    if len(t) < 2 or not np.all(np.isfinite(t)):
        raise DataError(f"{name}: time_s needs at least two finite samples")
    for c in REQUIRED[1:]:
        cols[c] = _fill(cols[c], name, c)
    running = (
        _fill(cols["engine_running"], name, "engine_running") > 0.5
        if "engine_running" in cols
        else cols["engine_speed_rpm"] > 300.0
    )
    pump = cols.get("coolant_pump_duty_pct")
    fan = cols.get("fan_duty_pct")
    trace = Trace(
        time_s=t,
        engine_speed_rad_s=np.where(running, np.maximum(cols["engine_speed_rpm"], 0.0), 0.0) * RPM,
        bmep_Pa=cols["bmep_bar"] * 1e5,
        vehicle_speed_m_s=np.maximum(cols["vehicle_speed_kmh"], 0.0) * KMH,
        engine_running=running,
        temp_ambient_K=cols["ambient_temp_degC"] + ZERO_DEGC_K,
        coolant_pump_duty=None if pump is None else pump / 100.0,
        fan_duty=None if fan is None else fan / 100.0,
    )
    names = [*CHANNELS, *(c for c in channel_map or {} if c not in CHANNELS)]
    measured = {c: cols[c] + ZERO_DEGC_K for c in names if c in cols}
    return Recording(name, trace, measured, cols)


def _fill(values: FloatArray, name: str, column: str) -> FloatArray:
    ok = np.isfinite(values)
    if not ok.any():
        raise DataError(f"{name}: column {column} has no valid value")
    if ok.all():
        return values
    idx = np.arange(len(values))
    return np.interp(idx, idx[ok], values[ok])


def sniff_preset(path: Path) -> str:
    """The import preset of a table from its header line."""
    try:
        with path.open("rb") as fh:
            head = fh.readline(4096).decode("utf-8", errors="replace")
    except OSError as exc:
        raise DataError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    if "ENGINE_RUN_TINE" in head or "ENGINE_RPM" in head:
        return "carobd"
    if "Engine Coolant Temperature" in head:
        return "kit-seat-leon"
    return "generic"


def read_recording(
    path: str | Path,
    preset: str | None = None,
    vehicle: Any = None,
    inputs: str | Path | None = None,
    channel_map: Mapping[str, str] | None = None,
    **options: float,
) -> Recording:
    """Read a table (CSV/Parquet) through the import presets into a recording.

    `preset` None: CAN logs by their suffix (decoded with the input map `inputs`, default the
    service's contract, `calibration.canlog`);
    tables by their header: the carobd and KIT Seat Leon OBD logs, else `generic`.
    The OBD presets estimate BMEP through `vehicle` (see `vtms_ecu.recordings`).
    """
    from vtms_ecu.recordings import read_recording as read_table

    p = Path(path)
    if not p.is_file():
        raise DataError(f"{p}: no such file")
    from vtms_ecu.calibration.canlog import is_can_log, read_can_log

    if preset in (None, "can") and is_can_log(p):
        return read_can_log([p], inputs=inputs, vehicle=vehicle)
    if preset is None:
        preset = "generic" if p.suffix.lower() in (".parquet", ".pq") else sniff_preset(p)
    df = read_table(p, preset, vehicle, **options)
    return recording_from_frame(df, p.stem, channel_map)
